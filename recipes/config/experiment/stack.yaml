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
  # The paper's planner is random shooting with 500 candidates; with the *exact* Stack dynamics as
  # its model it reaches only 0.64 success on Stack-I (it commits to half-right objects, which a
  # tower cannot undo), so the preset uses beam search over the 50 joint actions instead.
  # planner.kind=random_shooting restores the paper's.
  kind: beam
  beam_width: 32
  horizon: 5
  num_candidates: 500
  gamma: 0.99
  epsilon: 0.4
discovery:
  # PC order-1 screening (README, "Discovery"): a slot's colour and shape are empty together, and
  # lower slots stand in for the one below; screening halves the false positives (5 seeds: SHD
  # 13.8 vs 30 on Stack-I) at equal or better success.
  screening: true
