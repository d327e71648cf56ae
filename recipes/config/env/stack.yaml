name: Stack
tag: ${env.setting}
description: tower of ${env.num_slots} slots
id: grader/Stack-v0
setting: I            # I | S | C
num_slots: 5
num_colors: 5
num_shapes: 5
max_steps: 5
stack_penalty: 0.1
goal_seed: 0
tied_slots: true      # one tied node type for the slots' colours, one for their shapes (false: untied ablation)
