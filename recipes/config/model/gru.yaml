kind: gru             # GRADER's per-node GRU world model (baselines: recipes/config/method/)
hidden_size: 32       # paper's table for Chemistry (the authors' code: 64)
lr: 0.001
batch_size: 256
buffer_size: 4000
epochs: 20            # passes over the buffer after each collected batch (~ one episode)
max_optim_steps: 64   # cap on gradient steps per batch (see README, "Protocol")
normalize: true       # continuous nodes: inputs standardised, outputs residual and scaled by buffer statistics (CausalWorldModel.set_normalization); no effect on categorical layouts
event_replay: 0       # > 0: that many transitions in which a goal node changed appended to every fitting batch (EventReplayHook; not the paper's)
hard_replay: 0        # > 0: that many of the buffer's worst-fit transitions (per node, by the model's loss) appended to every fitting batch (HardExampleReplayHook; not the paper's)
instance_pool: null   # "largest" / "mean": an untied target reading a tied group reads every object of it, one pass per object, absent objects left out, passes pooled (CausalWorldModel(instance_pool=...); needs the layout's absent marker, e.g. Crash)
hard_per_node: 16     # worst-fit transitions kept per state node for hard_replay
