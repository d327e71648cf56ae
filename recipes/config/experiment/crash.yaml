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
  # The paper's 10 passes over the buffer after every episode, not capped (the project's default cap
  # of 64 steps, "Protocol" in the README, is for the 2-core budget): ceil(10 * 10000 / 256) = 391
  # steps at a full buffer, at most 235 in a 200-episode run. Oracle-graph Crash-I, hidden 32, seed 0,
  # 200 episodes: final test 20 / 30 uncapped (max_optim_steps=256) vs 9 / 30 capped at 64.
  max_optim_steps: 400
  # Not the paper's: the transitions where a pedestrian was hit are appended (16 per batch) to
  # every fitting batch (EventReplayHook), and the planner reads the predicted hit probability
  # (planner.reward below). Oracle-graph Crash-I, hidden 32, seed 0, 200 episodes, final models
  # re-tested on the same 30 test episodes: 1 / 30 without either (3 hits in the buffer after
  # 200 episodes), 11 / 30 with both (45 hits); README "Environments", Crash.
  event_replay: 16
planner:
  kind: random_shooting
  horizon: 20
  num_candidates: 1000
  gamma: 0.99
  epsilon: 0.5
  reward: expected_dense   # the mean predicted probability of the goal nodes' desired values (not flat before a hit is foreseen)
discovery:
  # Discovery reads the 2000 most recent transitions, not the whole 10000-transition buffer: on
  # Crash data more transitions made the graph worse (SHD with conditioning=all + refine at 512 / 256 features, one data
  # set: 19 at n = 2000, 27 at 4000, 54 at 10000; the first 2000 of the 10000: 19), because with
  # more samples the test detects what the restricted model fails to fit (README, "Discovery").
  window: 2000
  # Every candidate edge given all other sources, then every kept edge again given the target's
  # other kept parents (README, "Discovery"). On benchmark Crash data (2 x 2000 transitions) the
  # SHD was 84 with the (v_t, a_t) sets of conditioning=target; with conditioning=all and refine on
  # top, at the default feature sizes, 35 / 36 / 28 after the first level and 26 / 22 / 25 after
  # refine on three data sets (FCIT: 33 / 35 / 39). conditioning=all alone has a 3.4 % false-positive
  # rate at n = 400, the size of a run's early windows; with refine no false positive was kept in
  # the calibration scenario (0 of 2240 null pairs at n = 400, power 93 %).
  conditioning: all
  refine: true
  # The collision node changes only when a pedestrian is hit: too rarely for the regression test,
  # which on 2000 transitions with ~1 % hits found none of its 5 parents (SHD 26, crash0 reading only
  # itself). While a window holds fewer than 100 hits (with window 2000, i.e. <= 67 episodes of one
  # hit each: always), crash0/crash1 keep an edge from every source that varies (README, "Environments").
  min_informative: 100
