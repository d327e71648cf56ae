# GRADER on Chemistry (paper Algorithm 1). Override any key on the command line, e.g.
#   python recipes/grader.py env.num_objects=10 env.graph=collider seed=3 train_episodes=200
# Other envs with their paper hyper-parameters: python recipes/grader.py +experiment=stack env.setting=C
defaults:
  - env: chemistry
  - model: gru
  - planner: random_shooting
  - discovery: chi_square
  - collector: episodes
  - logger: offline
  - _self_
  # After _self_: a method may set top-level keys (the baselines set graph_mode: full); the
  # command line and +experiment presets still come last.
  - method: grader

seed: 0
device: cpu
threads: null              # torch threads of this process (null: torch's default); 1 for runs side by side
# discovered (default) | full (a truly full graph) | true (oracle) | offline (discovered once from
# random-policy data, then frozen) | random_policy (no model: uniform actions, for contrast)
graph_mode: discovered
train_episodes: 200
eval:
  every_episodes: 20        # periodic test on the test split (learning curve)
  episodes: 20              # test episodes per periodic test
  final_episodes: 200       # test episodes of the final success rate
progress_bar: true
checkpoint:
  every_batches: 10         # save the whole run state after every N collected batches (0: never)
  min_free_mb: 200          # refuse to start with less free disk space under the run folder
  keep: false               # keep checkpoint.pt (the last periodic save) after the run; the final model is model.pt
resume: false               # true: continue the run in hydra.run.dir from its checkpoint.pt (same config)
run_dir: ${hydra:runtime.output_dir}

hydra:
  run:
    dir: runs/${method}/${env.name}-${env.tag}/${graph_mode}/seed${seed}-${now:%Y%m%d-%H%M%S}
  sweep:
    dir: runs/${method}/multirun-${now:%Y%m%d-%H%M%S}
    subdir: ${method}-${env.name}-${env.tag}-${graph_mode}-seed${seed}
  job:
    chdir: false
