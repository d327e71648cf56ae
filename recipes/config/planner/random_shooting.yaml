kind: random_shooting # random_shooting (the paper's) | cem (CategoricalCEMPlanner, same candidates per iteration)
cem_iterations: 4
horizon: 5
num_candidates: 700
gamma: 0.99
epsilon: 0.4          # epsilon-greedy exploration while training
reward: dense         # dense (share of goal nodes matched) | sparse
