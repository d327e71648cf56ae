# ICIN baseline (paper Sec. 5.1): DAgger imitation of the env's scripted expert by a
# goal-conditioned policy that reads the TRUE causal graph. Any env:
#   python recipes/icin.py                                # Chemistry, 5 objects, chain, setting I
#   python recipes/icin.py env=stack env.setting=C seed=1
# The icin.* hyper-parameters default to the paper's row for env.name (table below); override any
# of them on the command line, e.g. icin.hidden_size=32.
defaults:
  - env: chemistry
  - logger: offline
  - _self_

method: icin
graph_mode: "true"        # the policy is given the env's true graph (the paper's assumption)
seed: 0
device: cpu
threads: null              # torch threads of this process (null: torch's default); 1 for runs side by side
train_episodes: 200       # finished training episodes (as recipes/grader.py)

# Appendix, Table "Hyper-parameters of models used in experiments", ICIN rows.
paper:
  Stack: {lr: 0.001, buffer_size: 4000, hidden_size: 64}
  Unlock: {lr: 0.001, buffer_size: 10000, hidden_size: 128}
  Crash: {lr: 0.0001, buffer_size: 10000, hidden_size: 256}
  Chemistry: {lr: 0.001, buffer_size: 4000, hidden_size: 64}

icin:
  lr: ${paper.${env.name}.lr}
  buffer_size: ${paper.${env.name}.buffer_size}   # DAgger's aggregated data set (most recent kept)
  hidden_size: ${paper.${env.name}.hidden_size}
  num_layers: 3
  embed_dim: 32             # edge embeddings and attended graph context
  batch_size: 256
  epochs: 20                # passes over the buffer after every DAgger iteration
  max_optim_steps: 200      # cap on the gradient steps of one iteration
dagger:
  iteration_episodes: 10    # one DAgger iteration = one collector batch of this many episodes' frames
  beta_decay: 0.5           # beta_i = beta_decay ** i: iteration 0 is the pure expert
eval:
  every_episodes: 20        # periodic test on the test split (learning curve)
  episodes: 20              # test episodes per periodic test
  final_episodes: 200       # test episodes of the final success rate
progress_bar: true
checkpoint:                 # as recipes/grader.py: resume a killed run with resume=true
  every_batches: 10
  min_free_mb: 200
  keep: false
resume: false
run_dir: ${hydra:runtime.output_dir}

hydra:
  run:
    dir: runs/${method}/${env.name}-${env.tag}/seed${seed}-${now:%Y%m%d-%H%M%S}
  sweep:
    dir: runs/${method}/multirun-${now:%Y%m%d-%H%M%S}
    subdir: ${method}-${env.name}-${env.tag}-seed${seed}
  job:
    chdir: false
