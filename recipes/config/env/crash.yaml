name: Crash
tag: ${env.setting}
description: pedestrian, autonomous car and Car 1-3 on highway-env
id: grader/Crash-v0
setting: I            # I | S | C
scene: parked         # parked (Car 1 stands beside the crossing) | open (the start before 2026-12-17)
# Pedestrians' steering limit (deg). 20 in the recipes since 2026-12-18 (uniform random actions hit
# the pedestrian in 7.3 % of the Crash-I test episodes, 1.3 % at 60; GRADER Crash-I seeds 0-4 at 20
# vs 60: docs/crash.md). grader_envs.CrashEnv's default is 20 too since 2026-12-18 (the benchmark
# data sets keep 60, highway-env's bicycle limit); env.ped_steering=60 reproduces the earlier recipe figures.
ped_steering: 20
max_steps: 30
