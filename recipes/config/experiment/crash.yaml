# @package _global_
# GRADER on Crash with the paper's hyper-parameters (Appendix, Table "Hyper-parameters", Crash column):
#   python recipes/grader.py +experiment=crash env.setting=S
# The action is continuous (8 dims in [-1, 1]): random shooting samples uniformly in the Bounded spec.
defaults:
  - override /env: crash

model:
  hidden_size: 128
  lr: 0.0001
  buffer_size: 10000
  epochs: 10
planner:
  kind: random_shooting
  horizon: 20
  num_candidates: 1000
  gamma: 0.99
  epsilon: 0.5
discovery:
  window: 10000
  # conditioning: all (every candidate edge given all other sources) took the Crash SHD from 84 to
  # 45 on benchmark data, but its false-positive rate is 3.4 % at n = 400 (README, Discovery), and
  # a run's early discoveries see windows that small: opt in with discovery.conditioning=all.
  conditioning: target
