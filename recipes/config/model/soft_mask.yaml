# TICSA's transition model (SoftMaskWorldModel): one MLP per state node over softly masked sources.
# Per-environment values of the paper's table (Appendix, "Hyper-parameters", TICSA rows) are looked
# up by env.name; the +experiment presets set hidden_size (32 / 64 / 128 / 32, the same as GRADER's).
kind: soft_mask
hidden_size: 32
lr: 0.001
batch_size: 256
buffer_size: 20000    # the paper's TICSA buffer (Stack / Chemistry); +experiment presets set GRADER's
epochs: 20
max_optim_steps: 64
normalize: true       # continuous nodes: inputs standardised, outputs residual and scaled by buffer statistics (NodeWorldModelBase.set_normalization); no effect on categorical layouts
mask_init: 1.0        # "initialized mask coef.": initial edge logit (probability 0.73), see SoftMaskWorldModel
sparsity: ${model.paper_sparsity[${env.name}]}   # weight of the l1 penalty on the edge probabilities
paper_sparsity: {Stack: 0.5, Unlock: 1.0, Crash: 0.2, Chemistry: 0.5}
weight_decay: 0.01    # L2 on the MLP weights (not the mask): a shrinking mask cannot be undone for free
