# @package _global_
# GRADER on Crash with the paper's hyper-parameters (Appendix, Table "Hyper-parameters", Crash column):
#   python recipes/grader.py +experiment=crash env.setting=S
# The action is continuous (8 dims in [-1, 1]): random shooting samples uniformly in the Bounded spec.
defaults:
  - override /env: crash

model:
  hidden_size: 128
  # The paper's, for hidden 128. At hidden 32 model.lr=0.0003 did better (Crash-I 51.3 vs 39.3 %,
  # Crash-S 62.7 vs 54.0 %, Crash-C 46.0 vs 16.0 %, each over seeds 0-4; docs/crash.md):
  # the CPU preset +experiment=crash_cpu uses it. 3e-4 at hidden 128 not run.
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
  # 200 episodes), 11 / 30 with both (45 hits); docs/crash.md.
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
  # more samples the test detects what the restricted model fails to fit (docs/discovery.md).
  window: 2000
  # Every candidate edge given all other sources, then every kept edge again given the target's
  # other kept parents (docs/discovery.md). On benchmark Crash data (2 x 2000 transitions) the
  # SHD was 84 with the (v_t, a_t) sets of conditioning=target; with conditioning=all and refine on
  # top, at the default feature sizes, 35 / 36 / 28 after the first level and 26 / 22 / 25 after
  # refine on three data sets (FCIT: 33 / 35 / 39). conditioning=all alone has a 3.4 % false-positive
  # rate at n = 400, the size of a run's early windows; with refine no false positive was kept in
  # the calibration scenario (0 of 2240 null pairs at n = 400, power 93 %).
  conditioning: all
  refine: true
  # The collision node changes only when a pedestrian is hit (~1 % of the transitions): with
  # conditioning=all and refine the test finds at most 2 of its 5 parents (each is largely redundant
  # given the others). While crash0/crash1 have fewer than 100 hits (always, in a 200-episode run),
  # their columns are tested with the small (v_t, a_t) sets instead, unrefined (rare_events=test:
  # all 5 parents on 4 benchmark data sets of 2000 transitions, SHD 34 -> 17 on average against
  # keeping every varying source), on the window plus every older hit in the buffer (rare_pool).
  min_informative: 100
  rare_events: test
  rare_pool: buffer
  # Below ~11 hits the test cannot reach eta = 0.01 (its p-value is at least Phi(-sqrt(k / 2))), so
  # crash0 would read nothing and the planner could never foresee a hit (measured: 2 hits in 130
  # episodes, seed 0). Sources with p < 2 x that floor are kept instead: on Crash data with 5 hits
  # kept (4 sets), 15 of the 20 true parents and 1 non-parent (docs/discovery.md, "Rare events with continuous nodes").
  # rare_slack=16 (Crash-I, hidden 32, seeds 0-4): 30.0 % vs 39.3 % at 2, though crash0 then had
  # 4 of its 5 parents on every seed (docs/crash.md).
  rare_slack: 2.0
