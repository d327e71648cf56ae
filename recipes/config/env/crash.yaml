name: Crash
tag: ${env.setting}
description: pedestrian, autonomous car and Car 1-3 on highway-env
id: grader/Crash-v0
setting: I            # I | S | C
scene: parked         # parked (Car 1 stands beside the crossing) | open (the start before 2026-12-17)
ped_steering: 60     # pedestrians' steering limit (deg); 20: random actions spin them less (README, "Crash")
max_steps: 30
