kind: rgcn            # R-GCN on the full graph (method=gnn)
hidden_size: 32       # vertex feature width (the paper gives none for its GNN: GRADER's GRU width)
num_layers: 2         # R-GCN layers
lr: 0.001
batch_size: 256
buffer_size: 4000
epochs: 20            # passes over the buffer after each collected batch (~ one episode)
max_optim_steps: 64   # cap on gradient steps per batch (see README, "Protocol")
normalize: true       # continuous nodes: inputs standardised, outputs residual and scaled by buffer statistics (NodeWorldModelBase.set_normalization); no effect on categorical layouts
