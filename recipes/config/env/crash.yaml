name: Crash
tag: ${env.setting}
description: pedestrian, autonomous car and Car 1-3 on highway-env
id: grader/Crash-v0
setting: I            # I | S | C
max_steps: 30
