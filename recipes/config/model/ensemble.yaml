kind: ensemble        # PETS's ensemble of probabilistic MLPs (method=pets)
hidden_size: 32       # paper's PETS table: 32 (Chemistry, Stack), 64 (Unlock), 128 (Crash)
num_layers: 2         # hidden layers per member
ensemble_size: 5
lr: 0.001
batch_size: 256
buffer_size: 4000
epochs: 20            # passes over the buffer after each collected batch (~ one episode)
max_optim_steps: 64   # cap on gradient steps per batch (see README, "Protocol")
normalize: true       # continuous nodes: inputs standardised, outputs residual and scaled by buffer statistics (NodeWorldModelBase.set_normalization); no effect on categorical layouts
