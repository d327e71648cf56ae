wandb: true
wandb_mode: offline   # offline (default, no network) | online (needs a W&B login)
project: torchrl_grader
csv: true
