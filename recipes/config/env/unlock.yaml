name: Unlock
tag: ${env.setting}
description: ${env.size}x${env.size} room on minigrid
id: grader/Unlock-v0
setting: I            # I | S | C
size: 4               # minigrid's Unlock room (6 x 6 with walls); see grader_envs.UnlockEnv
max_steps: 15
