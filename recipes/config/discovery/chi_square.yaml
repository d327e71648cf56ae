every_episodes: 10
window: 4000          # most recent transitions used by each discovery
eta: 0.01
test: conditional     # conditional | marginal (the paper's)
min_samples: 20
conditioning: target  # target: (v_t, a_t) sets | all: every other source (continuous/mixed layouts)
screening: false      # PC order-1 screening of state parents (see README, Discovery)
interactions: false   # order-1 search for parents that act only with a partner (docs/discovery.md)
min_informative: 0    # keep the edges of targets with 1..min_informative-1 events (rare events)
refine: false         # re-test kept edges given the target's other kept parents (continuous/mixed layouts)
rare_events: null     # rare categorical targets under min_informative: test (default with continuous nodes) | keep
rare_pool: window     # window | buffer: a rare target's events among the buffer's older transitions join its test
rare_slack: 0.0       # with rare_events=test: level max(eta, slack * attainable p-value) for rare targets with few events
rare_test: regression # with rare_events=test: regression | permutation (energy-distance permutation test of a rare target's sources) | either
min_effect: 0.0       # regression-tested edges also need this effect size (share of the target's variance; docs/discovery.md)
tied_sources: false   # an untied target reading one instance of a tied type reads all (docs/crash.md)
hold_parents: []      # these state nodes' parent sets only grow across discoveries (Crash: [crash0,crash1], 3 seeds tried; docs/crash.md)
oracle_columns: []    # ablation: these state nodes' parents taken from the true graph after every discovery (docs/crash.md)
offline_episodes: 100 # random-policy episodes for graph_mode=offline
