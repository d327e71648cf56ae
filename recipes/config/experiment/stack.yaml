# @package _global_
# GRADER on Stack with the paper's hyper-parameters (Appendix, Table "Hyper-parameters", Stack column):
#   python recipes/grader.py +experiment=stack env.setting=S
defaults:
  - override /env: stack

model:
  hidden_size: 32
  lr: 0.001
  buffer_size: 4000
  epochs: 20
planner:
  kind: random_shooting   # the action has 3 nodes (MultiOneHot): CEM / beam search take one categorical node
  horizon: 5
  num_candidates: 500
  gamma: 0.99
  epsilon: 0.4
