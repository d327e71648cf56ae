horizon: 5
num_candidates: 700
gamma: 0.99
epsilon: 0.4          # epsilon-greedy exploration while training
reward: dense         # dense (share of goal nodes matched) | sparse
