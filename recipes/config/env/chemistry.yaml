name: Chemistry
tag: ${env.setting}-n${env.num_objects}-${env.graph}   # run-folder name part
description: ${env.num_objects} objects, ${env.graph} graph
id: grader/Chemistry-v0
num_objects: 5
num_colors: 5
graph: chain          # chain | collider | full | jungle | random
setting: I            # I | S
max_steps: 10
mechanism_seed: 0
