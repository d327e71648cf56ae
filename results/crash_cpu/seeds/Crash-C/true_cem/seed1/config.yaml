env:
  name: Crash
  tag: C
  description: pedestrian, autonomous car and Car 1-3 on highway-env
  id: grader/Crash-v0
  setting: C
  scene: parked
  ped_steering: 20
  max_steps: 30
model:
  kind: gru
  hidden_size: 32
  lr: 0.0003
  batch_size: 256
  buffer_size: 10000
  epochs: 10
  max_optim_steps: 400
  normalize: true
  event_replay: 16
  hard_replay: 0
  instance_pool: null
  hard_per_node: 16
planner:
  kind: cem
  cem_iterations: 4
  beam_width: 128
  horizon: 20
  num_candidates: 250
  gamma: 0.99
  epsilon: 0.5
  reward: expected_dense
  explore: none
  explore_scale: 0.5
  random_until_events: 0
discovery:
  every_episodes: 10
  window: 2000
  eta: 0.01
  test: conditional
  min_samples: 20
  conditioning: all
  screening: false
  interactions: false
  min_informative: 100
  refine: true
  rare_events: test
  rare_pool: buffer
  rare_slack: 2.0
  rare_test: regression
  min_effect: 0.0
  tied_sources: false
  hold_parents: []
  oracle_columns: []
  offline_episodes: 100
collector:
  init_random_frames: 50
  frames_per_batch: 30
logger:
  wandb: true
  wandb_mode: offline
  project: torchrl_grader
  csv: true
seed: 1
device: cpu
threads: 1
graph_mode: 'true'
train_episodes: 200
eval:
  every_episodes: 50
  episodes: 10
  final_episodes: 30
progress_bar: false
checkpoint:
  every_batches: 10
  min_free_mb: 200
  keep: false
resume: false
run_dir: runs/cem_learn/C_s1
method: grader
