# Goal-conditioned SAC baseline (paper Sec. 5.1), from TorchRL's SAC losses. Any env:
#   python recipes/sac.py                                # Chemistry, 5 objects, chain, setting I
#   python recipes/sac.py env=stack env.setting=S seed=2
# The sac.* hyper-parameters default to the paper's row for env.name (table below); override any
# of them on the command line, e.g. sac.lr=0.0003.
defaults:
  - env: chemistry
  - logger: offline
  - _self_

method: sac
seed: 0
device: cpu
threads: null              # torch threads of this process (null: torch's default); 1 for runs side by side
train_episodes: 200       # finished training episodes (as recipes/grader.py)

# Appendix, Table "Hyper-parameters of models used in experiments", SAC rows.
paper:
  Stack: {lr: 0.001, buffer_size: 4000, tau: 0.005, hidden_size: 64}
  Unlock: {lr: 0.001, buffer_size: 10000, tau: 0.005, hidden_size: 128}
  Crash: {lr: 0.0001, buffer_size: 10000, tau: 0.0001, hidden_size: 256}
  Chemistry: {lr: 0.001, buffer_size: 4000, tau: 0.005, hidden_size: 64}

sac:
  lr: ${paper.${env.name}.lr}
  buffer_size: ${paper.${env.name}.buffer_size}
  tau: ${paper.${env.name}.tau}               # Polyak factor of the target Q networks
  hidden_size: ${paper.${env.name}.hidden_size}
  num_layers: 2                               # hidden layers of the actor and critic MLPs
  update_iterations: 3                        # gradient steps per collected environment step
  # Entropy coefficient: the paper's 0.2, fixed. Reaching the goal ends the episode, and with
  # gamma 0.99 the entropy bonus of *not* ending it (about alpha * log|A| / (1 - gamma)) outweighs
  # the goal reward of 1, so SAC learns to avoid goals at this alpha (2-object, 3-colour Chemistry,
  # 150 episodes: test success 0.00, vs 0.92 with sac.alpha=0.01; a uniform policy gets 0.66).
  alpha: 0.2
  fixed_alpha: true
  target_entropy_weight: 0.98                 # discrete actions with fixed_alpha=false: target entropy share
  batch_size: 256
  gamma: 0.99
collector:
  init_random_frames: 50                      # uniform actions first (as GRADER's collector)
  frames_per_batch: ${env.max_steps}          # one batch ~ one episode
eval:
  every_episodes: 20        # periodic test on the test split (learning curve)
  episodes: 20              # test episodes per periodic test
  final_episodes: 200       # test episodes of the final success rate
  exploration: deterministic  # deterministic: the actor's mean (TanhNormal) or mode | random: its samples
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
