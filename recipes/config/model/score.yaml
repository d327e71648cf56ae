# The paper's "Score" ablation (ScoreWorldModel): GRADER's per-node GRU model over all sources, gated
# by a learned soft adjacency (straight-through Gumbel-sigmoid samples in training, the thresholded
# graph when planning). The paper gives no sparsity weight for Score: TICSA's per-environment values
# are used (looked up by env.name).
kind: score
hidden_size: 32
lr: 0.001
batch_size: 256
buffer_size: 4000
epochs: 20
max_optim_steps: 64
normalize: true       # continuous nodes: inputs standardised, outputs residual and scaled by buffer statistics (NodeWorldModelBase.set_normalization); no effect on categorical layouts
mask_init: 1.0        # initial edge logit (probability 0.73)
temperature: 1.0      # Gumbel-sigmoid temperature
sparsity: ${model.paper_sparsity[${env.name}]}
paper_sparsity: {Stack: 0.5, Unlock: 1.0, Crash: 0.2, Chemistry: 0.5}
