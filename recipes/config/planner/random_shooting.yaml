kind: random_shooting # random_shooting (the paper's) | cem (CategoricalCEMPlanner; BoundedCEMPlanner for a Bounded action, Crash) | beam (BeamSearchPlanner)
cem_iterations: 4     # kind=cem: CEM iterations of num_candidates sequences each
beam_width: 128       # kind=beam: distinct branches kept per depth (cost: horizon x width x n_actions steps)
horizon: 5
num_candidates: 700
gamma: 0.99
epsilon: 0.4          # epsilon-greedy exploration while training
reward: dense         # dense (share of goal nodes matched) | sparse | expected_dense | expected_sparse (their expectations under the model)
explore: none         # none | similarity: while training, reward += bonus of untried goal-parent contexts like the goal's events (EventSimilarityBonus; not the paper's)
explore_scale: 0.5    # explore=similarity: bonus of an untried context one parent away from an event
random_until_events: 0 # >= 1: uniform random actions while collecting until the buffer holds that many goal events (RandomUntilEventsHook; not the paper's). Crash-I, 5 seeds, =1: discovered graph 18.0 % vs 39.3 % off; oracle seeds 1-3 73.3 % vs 52.2 % (docs/crash.md)
