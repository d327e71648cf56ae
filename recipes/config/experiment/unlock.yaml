# @package _global_
# GRADER on Unlock with the paper's hyper-parameters (Appendix, Table "Hyper-parameters", Unlock column):
#   python recipes/grader.py +experiment=unlock env.setting=S
defaults:
  - override /env: unlock

model:
  hidden_size: 64
  lr: 0.001
  buffer_size: 10000
  epochs: 5
planner:
  kind: random_shooting
  horizon: 10
  num_candidates: 100
  gamma: 0.99
  epsilon: 0.4
discovery:
  window: 10000
