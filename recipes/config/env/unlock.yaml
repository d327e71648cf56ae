name: Unlock
tag: ${env.setting}
description: ${env.size}x${env.size} room on minigrid
id: grader/Unlock-v0
setting: I            # I | S | C
size: 5
max_steps: 15
