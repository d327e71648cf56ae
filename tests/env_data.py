"""Transition data from the envs' scripted experts, shared by the tests."""
from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDict


def unlock_transitions(env, episodes: int, p_expert: float = 0.5, seed: int = 0) -> TensorDict:
    """Training transitions of ``env`` (an ``UnlockEnv``): each action is the scripted expert's with
    probability ``p_expert``, uniform otherwise; episode ``ep`` is reset with seed ``ep``."""
    rng = np.random.default_rng(seed)
    obs, act, nxt = [], [], []
    for ep in range(episodes):
        o, _ = env.reset(seed=ep)
        for _ in range(env.max_steps):
            a = env.expert_action() if rng.random() < p_expert else int(rng.integers(6))
            o2, _, term, trunc, _ = env.step(a)
            obs.append(o["observation"]), act.append(np.eye(6)[a]), nxt.append(o2["observation"])
            o = o2
            if term or trunc:
                break
    return TensorDict({"observation": torch.as_tensor(np.array(obs)), "action": torch.as_tensor(np.array(act)).float(),
                       ("next", "observation"): torch.as_tensor(np.array(nxt))}, [len(obs)])
