# ICIL as a transition model (ICILWorldModel): next state from invariant features phi(s) and the
# action; per-environment noise features psi_e(s) reconstruct the state with phi; MINE estimates
# I(phi; psi), maximised by its statistics network and minimised by the encoders. Per-environment
# values of the paper's table (Appendix, "Hyper-parameters", ICIL rows) are looked up by env.name;
# the +experiment presets set hidden_size (32 / 64 / 128 / 32, the same as GRADER's).
kind: icil
hidden_size: 32
lr: 0.001
batch_size: 256
buffer_size: 20000    # the paper's ICIL buffer (Stack / Chemistry); +experiment presets set GRADER's
epochs: 20
max_optim_steps: 64
normalize: true       # continuous nodes: inputs standardised, outputs residual and scaled by buffer statistics (NodeWorldModelBase.set_normalization); no effect on categorical layouts
num_envs: ${model.paper_num_envs[${env.name}]}   # training environments (recipe: round robin per episode)
mine_hidden_size: ${model.hidden_size}           # the paper's MINE hiddens equal its MLP hiddens
mine_lr: 0.0001
mi_weight: 1.0              # weight of I(phi; psi) for the encoders
reconstruction_weight: 1.0  # weight of the state reconstruction from [phi, psi_e]
paper_num_envs: {Stack: 5, Unlock: 3, Crash: 3, Chemistry: 5}
