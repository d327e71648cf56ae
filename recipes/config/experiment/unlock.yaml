# @package _global_
# GRADER on Unlock with the paper's hyper-parameters (Appendix, Table "Hyper-parameters", Unlock column):
#   python recipes/grader.py +experiment=unlock env.setting=S
defaults:
  - override /env: unlock

# The paper does not state its Unlock training budget. With Chemistry's 200 episodes the learning
# curves were still rising at the end (docs/unlock.md); 400 episodes (6000 transitions,
# within the paper's 10000-transition buffer) is this project's Unlock protocol.
train_episodes: 400

model:
  hidden_size: 64
  lr: 0.001
  buffer_size: 10000
  epochs: 5
planner:
  # The paper's planner is random shooting with 100 candidates. Rewards are flat until a door opens,
  # so the preset searches instead: deduplicated beam search keeps up to 256 distinct imagined
  # states per depth (with the exact dynamics as its model it solves every Unlock-I and Unlock-C test
  # episode, 40 of 40 each). planner.kind=random_shooting restores the paper's.
  kind: beam
  beam_width: 256
  horizon: 10
  num_candidates: 100
  gamma: 0.99
  epsilon: 0.4
  # Not the paper's: directed exploration of the doors' opening (EventSimilarityBonus; README,
  # "Unlock results"). The door opens where the agent's row equals the door's, learned per row, and
  # a row the door never opened in stays flat for the planner; the bonus sends the agent, while
  # collecting, to untried contexts one or two parents away from a seen opening. Unlock-C, 5 seeds:
  # 73.8 +- 32.2 % without, 92.5 +- 9.6 % with it; with it Unlock-I 98.0 +- 1.7 %, Unlock-S
  # 93.6 +- 3.9 % (5 seeds each, README). planner.explore=none: the paper's.
  explore: similarity
  explore_scale: 0.5
discovery:
  window: 10000
  # The door opens where the agent's row equals the door's row: neither row alone is dependent on
  # the door's next state, so the first-level test misses both; the order-1 interaction search
  # finds them (docs/discovery.md). Screening stays off: it would remove such pairs' partners.
  interactions: true
  # Until the door has opened 20 times in the window, keep all of its parents (docs/discovery.md, "Rare
  # events"): the model can then learn the first openings, and the planner goes back for more.
  # Seed 1 of Unlock-I: 5.0 % without, 46.5 % with (seed 0 of Unlock-C: 0.5 % -> 70.5 %).
  min_informative: 20
