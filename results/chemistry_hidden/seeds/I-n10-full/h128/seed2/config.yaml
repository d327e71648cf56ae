env:
  name: Chemistry
  tag: I-n10-full
  description: 10 objects, full graph
  id: grader/Chemistry-v0
  num_objects: 10
  num_colors: 5
  graph: full
  setting: I
  max_steps: 10
  mechanism_seed: 0
model:
  kind: gru
  hidden_size: 128
  lr: 0.001
  batch_size: 256
  buffer_size: 4000
  epochs: 20
  max_optim_steps: 64
  normalize: true
  event_replay: 0
  hard_replay: 0
  instance_pool: null
  hard_per_node: 16
planner:
  kind: random_shooting
  cem_iterations: 4
  beam_width: 128
  horizon: 5
  num_candidates: 700
  gamma: 0.99
  epsilon: 0.4
  reward: dense
  explore: none
  explore_scale: 0.5
  random_until_events: 0
discovery:
  every_episodes: 10
  window: 4000
  eta: 0.01
  test: conditional
  min_samples: 20
  conditioning: target
  screening: false
  interactions: false
  min_informative: 0
  refine: false
  rare_events: null
  rare_pool: window
  rare_slack: 0.0
  rare_test: regression
  min_effect: 0.0
  tied_sources: false
  hold_parents: []
  oracle_columns: []
  offline_episodes: 100
collector:
  init_random_frames: 50
  frames_per_batch: 10
logger:
  wandb: true
  wandb_mode: offline
  project: torchrl_grader
  csv: true
seed: 2
device: cpu
graph_mode: discovered
train_episodes: 200
eval:
  every_episodes: 20
  episodes: 20
  final_episodes: 200
progress_bar: false
checkpoint:
  every_batches: 10
  min_free_mb: 200
  keep: false
resume: false
run_dir: runs/chem_h128/s2
method: grader
