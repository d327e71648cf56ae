# @package _global_
# The Crash preset sized for a CPU (the protocol of the README's Crash table; the 20-degree runs of
# docs/crash.md passed its settings as overrides, with model.lr=0.0001):
#   python recipes/grader.py +experiment=crash_cpu env.setting=I seed=0
# It is +experiment=crash (the paper's hyper-parameters) with these changes:
# - GRU hidden 32 instead of 128, for CPU time (one planning call of 1000 x 20 on the true graph,
#   one thread: 0.51 s against 3.4 s; benchmarks/crash_planning_speed.py);
# - Adam 3e-4 instead of the paper's 1e-4 (which is for hidden 128): at hidden 32, over the 15 seeds
#   run with both (seeds 0-4 of Crash-I, S and C), 3e-4 was better on 12 and worse on 3;
#   Crash-I 51.3 vs 39.3 %, Crash-S 62.7 vs 54.0 % (seed 2: 0 / 30, its collision node lost its
#   parents), Crash-C 46.0 vs 16.0 %; docs/crash.md. model.lr=0.0001 gives the earlier tables' runs;
# - 10 test episodes every 50 training episodes and 30 in the final test (the paper's final test
#   is 200 episodes: eval.final_episodes=200).
defaults:
  - crash
  - _self_

model:
  hidden_size: 32
  lr: 0.0003
eval:
  every_episodes: 50
  episodes: 10
  final_episodes: 30
