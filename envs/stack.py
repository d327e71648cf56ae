"""Stack: build a tower of coloured shapes (GRADER, Sec. 5.1 and Appendix "Environment Design").

Never released by the authors; built here from the paper's description: 5 shapes x 5 colours, at each
step the agent stacks one object of a chosen colour and shape or stops; the state is the colour and
shape of every object in the tower; a reward when the goal tower is built and a penalty for each
object stacked; at most 5 steps.

State (10 categorical nodes, 60 dims)
    ``num_slots`` (5) tower slots, bottom first; slot ``i`` has a colour node ``colour{i}`` and a
    shape node ``shape{i}``, each categorical with ``5 + 1`` values, the last one meaning *empty*.
    The paper's state has 50 dims (5 slots x (5 + 5)); a one-hot categorical node cannot encode an
    empty slot without an extra value, so each node has 6 values and the state 60 dims.

Action (3 categorical nodes, 12 dims, as in the paper)
    ``colour`` (5), ``shape`` (5), ``stop`` (2: 0 = stack, 1 = stop). Gymnasium space
    ``MultiDiscrete([5, 5, 2])``; through TorchRL's ``GymEnv`` a ``MultiOneHot`` spec.

Dynamics
    Stacking puts the object in the lowest empty slot. Colours and shapes follow two separate
    chains: ``colour{i}`` becomes the action's colour iff the action stacks, ``colour{i}`` is empty
    and ``colour{i-1}`` is not (or ``i = 0``); likewise for shapes. Every reachable tower has its
    colour and shape slots filled together, and reading the colour chain for colours and the shape
    chain for shapes keeps each node's parents minimal. A full tower does not change. Stop leaves
    the tower as it is and ends the episode.

True graph (derived from the code by interventions, :meth:`StackEnv.derive_true_graph`)
    ``colour{i}' <- colour{i}, colour{i-1}, action colour, action stop`` and
    ``shape{i}' <- shape{i}, shape{i-1}, action shape, action stop``: 38 edges.
    The paper's figure of true graphs draws Stack with 7 nodes without naming them; our reading is
    the per-slot template of this graph, which has exactly 7: the slot's colour and shape, the
    colour and shape of the slot below, and the three action nodes. With ``tied_slots`` that
    template is what the shared mechanisms learn; the 13-node graph here is its expansion over 5
    slots.

Reward and episode
    ``success_reward`` (1) and ``terminated`` when the tower equals the goal (every slot, empty ones
    included); ``-stack_penalty`` (0.1) for every object stacked. Stop ends the episode as
    ``truncated`` (in this project ``terminated`` means the goal was reached), as does the step limit
    ``max_steps`` (5); on the training split stop only leaves the tower unchanged (``end_on_stop``)
    and the episode goes on after the goal is built (``end_on_success``; the success reward is paid
    once). The tower starts empty.

Goals (``setting`` x ``split``)
    A goal is a tower of ``k`` objects. ``I``: ``k`` uniform in 1..5, colours and shapes uniform and
    independent, same for train and test. ``S``: in training every shape always comes with the same
    colour (a fixed permutation drawn from ``goal_seed``); at test colour and shape are independent.
    ``C``: ``k`` in 1..2 in training, 1..5 at test. Composition needs no retraining: the tower has
    5 fixed slots in every setting, empty slots are a value of the slot nodes, so longer test goals
    only ask for values the model has predicted during exploration (random actions fill all slots).

Tied slots (``tied_slots``)
    With ``tied_slots=True`` (the default) the colour nodes of all slots form one tied node type, and so do the
    shape nodes (``NodeLayout(tied=...)``): every slot's colour is predicted by one shared GRU /
    decoder from the same embeddings ("fill me with the action's colour if I am empty, the slot
    below is not and the action stacks"), so what is learnt on low slots, which the data show
    most, holds for the high ones that long goals need. The true graph is unchanged (the "slot
    below" edge joins two instances of a type and is kept as it is by :meth:`CausalGraph.tied`).
"""
from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from torchrl_grader.graph import CausalGraph, Node, NodeLayout

from .interventions import intervention_graph

__all__ = ["StackEnv", "SETTINGS", "SPLITS"]

SETTINGS = ("I", "S", "C")
SPLITS = ("train", "test")

# RGB of the 5 colours and of the background / empty slot, for rendering.
_PALETTE = np.array([[220, 50, 47], [38, 139, 210], [133, 153, 0], [181, 137, 0], [108, 113, 196]], dtype=np.uint8)


class StackEnv(gym.Env):
    """Goal-conditioned Stack env (see the module docstring for the full description).

    Args:
        setting (str): ``"I"``, ``"S"`` or ``"C"``.
        split (str): ``"train"`` or ``"test"`` goal distribution.
        num_slots (int): tower height. Default 5.
        num_colors (int): colours. Default 5.
        num_shapes (int): shapes. Default 5.
        max_steps (int): episode length limit. Default 5.
        success_reward (float): reward when the goal is reached. Default 1.0.
        stack_penalty (float): penalty per object stacked. Default 0.1.
        goal_seed (int): seed of the ``S`` setting's shape -> colour pairing. Default 0.
        end_on_stop (bool, optional): whether the stop action ends the episode. Default: on the
            test split only. In training, stop leaves the tower unchanged and the episode goes on:
            uniform exploration picks stop half of the time (it is one of the two values of the
            ``stop`` node), and ending episodes there would leave the model about two transitions
            per episode.
        end_on_success (bool, optional): whether building the goal tower ends the episode
            (``terminated``). Default: on the test split only; training episodes go on to
            ``max_steps`` (the success reward is paid once, ``info["is_success"]`` stays true), so
            the data also covers the slots above short training goals (setting ``C``).
        tied_slots (bool): tie the slots' colour nodes into one node type and the shape nodes
            into another (see "Tied slots" above). Default True; False gives every slot its own
            parameters (the untied ablation).
        render_mode (str, optional): ``"rgb_array"``.

    Examples:
        >>> import gymnasium as gym
        >>> import grader_envs
        >>> env = gym.make("grader/Stack-C-test-v0")
        >>> obs, info = env.reset(seed=0)
        >>> obs["observation"].shape, env.unwrapped.node_layout.num_state
        ((60,), 10)
        >>> obs, reward, terminated, truncated, info = env.step([2, 4, 0])  # stack a colour-2 shape-4 object
        >>> round(reward, 2), env.unwrapped.tower()[0]
        (-0.1, (2, 4))
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 2}

    def __init__(
        self,
        setting: str = "I",
        split: str = "train",
        num_slots: int = 5,
        num_colors: int = 5,
        num_shapes: int = 5,
        max_steps: int = 5,
        success_reward: float = 1.0,
        stack_penalty: float = 0.1,
        goal_seed: int = 0,
        end_on_stop: bool | None = None,
        end_on_success: bool | None = None,
        tied_slots: bool = True,
        render_mode: str | None = None,
    ):
        if setting not in SETTINGS:
            raise ValueError(f"Unknown setting {setting!r} for Stack; expected one of {SETTINGS}.")
        if split not in SPLITS:
            raise ValueError(f"Unknown split {split!r}; expected one of {SPLITS}.")
        for name, value in (("num_slots", num_slots), ("num_colors", num_colors), ("num_shapes", num_shapes)):
            if not isinstance(value, (int, np.integer)) or value < 2:
                raise ValueError(f"{name} must be an int >= 2, got {value!r}.")
        if setting == "S" and num_colors != num_shapes:
            raise ValueError("setting 'S' pairs every shape with one colour: num_colors must equal num_shapes.")
        if setting == "C" and num_slots < 3:
            raise ValueError("setting 'C' trains on goals of at most 2 objects: num_slots must be >= 3.")
        if not isinstance(max_steps, (int, np.integer)) or max_steps < 1:
            raise ValueError(f"max_steps must be an int >= 1, got {max_steps!r}.")
        if stack_penalty < 0:
            raise ValueError(f"stack_penalty must be >= 0, got {stack_penalty}.")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"Unknown render_mode {render_mode!r}; expected one of {self.metadata['render_modes']}.")
        self.setting, self.split = setting, split
        self.num_slots, self.num_colors, self.num_shapes = n, c, k = int(num_slots), int(num_colors), int(num_shapes)
        self.max_steps = int(max_steps)
        self.success_reward, self.stack_penalty = float(success_reward), float(stack_penalty)
        self.goal_seed = goal_seed
        self.end_on_stop = (split == "test") if end_on_stop is None else bool(end_on_stop)
        self.end_on_success = (split == "test") if end_on_success is None else bool(end_on_success)
        self.render_mode = render_mode
        # The S setting's training pairing: shape s always has colour pairing[s].
        self.pairing = np.random.default_rng(goal_seed).permutation(c)

        self.empty_colour, self.empty_shape = c, k
        # Node order: colour0, shape0, colour1, shape1, ... (slot by slot, bottom first).
        state_nodes = []
        for i in range(n):
            state_nodes += [Node(f"colour{i}", c + 1), Node(f"shape{i}", k + 1)]
        self.tied_slots = bool(tied_slots)
        tied = [tuple(f"colour{i}" for i in range(n)), tuple(f"shape{i}" for i in range(n))] if self.tied_slots else ()
        self.node_layout = NodeLayout(state_nodes, [Node("colour", c), Node("shape", k), Node("stop", 2)], tied=tied)
        dim = n * (c + 1 + k + 1)
        box = spaces.Box(0.0, 1.0, (dim,), np.float32)
        self.observation_space = spaces.Dict({"observation": box, "achieved_goal": box, "desired_goal": box})
        self.action_space = spaces.MultiDiscrete([c, k, 2])
        self._sizes = np.array([nd.size for nd in state_nodes])
        self._offsets = np.concatenate([[0], np.cumsum(self._sizes)[:-1]])
        self.true_graph = self.derive_true_graph()
        self._state = self.empty_state()
        self._goal = self.empty_state()
        self._steps = 0

    # dynamics -----------------------------------------------------------------------------------
    def empty_state(self) -> np.ndarray:
        """Codes ``[2 * num_slots]`` of the empty tower (colour, shape per slot)."""
        s = np.empty(2 * self.num_slots, dtype=np.int64)
        s[0::2], s[1::2] = self.empty_colour, self.empty_shape
        return s

    def batch_transition(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """Next node codes: ``states`` ``[B, 2 * num_slots]``, ``actions`` ``[B, 3]`` -> ``[B, 2 * num_slots]``.

        Pure (no episode bookkeeping) and defined on every combination of node values, so the true
        graph can be checked by intervening on any node.
        """
        states = np.asarray(states, dtype=np.int64)
        actions = np.asarray(actions, dtype=np.int64)
        stack = actions[:, 2] == 0
        nxt = states.copy()
        for chain, empty, value in ((0, self.empty_colour, actions[:, 0]), (1, self.empty_shape, actions[:, 1])):
            slots = states[:, chain::2]  # [B, n]
            below_filled = np.ones_like(slots, dtype=bool)
            below_filled[:, 1:] = slots[:, :-1] != empty
            target = (slots == empty) & below_filled & stack[:, None]
            nxt[:, chain::2] = np.where(target, value[:, None], slots)
        return nxt

    def transition(self, state: np.ndarray, action) -> np.ndarray:
        """:meth:`batch_transition` for one state ``[2 * num_slots]`` and one action ``[3]``."""
        return self.batch_transition(np.asarray(state)[None], np.asarray(action).reshape(1, 3))[0]

    def derive_true_graph(self, contexts: int = 4096, seed: int = 0) -> CausalGraph:
        """The transition graph of :meth:`batch_transition`, found by interventions.

        On ``contexts`` random (state, action) pairs — node values drawn independently, so states
        outside the reachable towers are included — each source node is set to every other value in
        turn; ``source -> target`` is an edge iff some change of the source changes the target's next
        value.
        """
        rng = np.random.default_rng(seed)
        lay = self.node_layout
        states = np.stack([rng.integers(0, nd.size, contexts) for nd in lay.state], 1)
        actions = np.stack([rng.integers(0, nd.size, contexts) for nd in lay.action], 1)
        # Bias towards the informative contexts: half of them with an empty slot above a filled one.
        half = contexts // 2
        height = rng.integers(0, self.num_slots, half)
        for i in range(self.num_slots):
            above = height <= i
            states[:half, 2 * i][above] = self.empty_colour
            states[:half, 2 * i + 1][above] = self.empty_shape
        return intervention_graph(lay, self.batch_transition, states, actions)

    # goals --------------------------------------------------------------------------------------
    def _sample_goal(self) -> np.ndarray:
        rng, n = self.np_random, self.num_slots
        max_objects = 2 if (self.setting == "C" and self.split == "train") else n
        k = int(rng.integers(1, max_objects + 1))
        shapes = rng.integers(0, self.num_shapes, k)
        if self.setting == "S" and self.split == "train":
            colours = self.pairing[shapes]
        else:
            colours = rng.integers(0, self.num_colors, k)
        goal = self.empty_state()
        goal[0:2 * k:2], goal[1:2 * k:2] = colours, shapes
        return goal

    def tower(self, state: np.ndarray | None = None) -> list[tuple[int, int]]:
        """``(colour, shape)`` of each stacked object, bottom first (of the current state by default)."""
        s = self._state if state is None else state
        return [(int(s[2 * i]), int(s[2 * i + 1])) for i in range(self.num_slots) if s[2 * i] != self.empty_colour]

    def expert_action(self) -> np.ndarray:
        """The scripted expert's action ``[colour, shape, stop]`` in the current state.

        While the tower is a strict prefix of the goal tower, stack the next goal object; otherwise
        stop (the goal is built, or a wrong object was stacked, which cannot be undone). From the
        empty tower it builds every goal in ``len(goal)`` steps. Stop carries colour and shape 0.
        """
        tower, goal = self.tower(), self.tower(self._goal)
        if len(tower) < len(goal) and tower == goal[: len(tower)]:
            colour, shape = goal[len(tower)]
            return np.array([colour, shape, 0], dtype=np.int64)
        return np.array([0, 0, 1], dtype=np.int64)

    # gym API ------------------------------------------------------------------------------------
    def _onehot(self, codes: np.ndarray) -> np.ndarray:
        out = np.zeros(int(self._sizes.sum()), dtype=np.float32)
        out[self._offsets + codes] = 1.0
        return out

    def _obs(self) -> dict[str, np.ndarray]:
        state = self._onehot(self._state)
        return {"observation": state, "achieved_goal": state.copy(), "desired_goal": self._onehot(self._goal)}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._state = self.empty_state()
        self._goal = self._sample_goal()
        self._steps = 0
        self._succeeded = False
        return self._obs(), {"is_success": False}

    def step(self, action):
        action = np.asarray(action, dtype=np.int64).reshape(-1)
        if action.shape != (3,) or not self.action_space.contains(action):
            raise ValueError(
                f"Invalid action {action!r}; expected [colour < {self.num_colors}, shape < {self.num_shapes}, stop in {{0, 1}}]."
            )
        before = self._state
        self._state = self.transition(before, action)
        self._steps += 1
        stacked = bool((self._state != before).any())
        success = bool(np.array_equal(self._state, self._goal))
        first = success and not self._succeeded
        self._succeeded |= success
        reward = (self.success_reward if first else 0.0) - (self.stack_penalty if stacked else 0.0)
        stopped = bool(action[2] == 1) and self.end_on_stop
        if self.end_on_success:
            truncated = (not success) and (stopped or self._steps >= self.max_steps)
            return self._obs(), float(reward), success, truncated, {"is_success": success}
        truncated = stopped or self._steps >= self.max_steps
        return self._obs(), float(reward), False, truncated, {"is_success": self._succeeded}

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        cell, n = 24, self.num_slots
        img = np.full((n * cell + 8, 2 * cell + 24, 3), 245, dtype=np.uint8)
        for col, codes in ((0, self._state), (1, self._goal)):  # tower on the left, goal on the right
            x0 = 4 + col * (cell + 16)
            for i, (colour, shape) in enumerate(self.tower(codes)):
                y0 = 4 + (n - 1 - i) * cell
                img[y0:y0 + cell - 2, x0:x0 + cell] = _draw_shape(shape, cell, _PALETTE[colour % len(_PALETTE)])
        return img


def _draw_shape(shape: int, size: int, rgb: np.ndarray) -> np.ndarray:
    """A ``[size - 2, size, 3]`` tile with shape ``shape`` (square, circle, triangle, diamond, cross, ...)."""
    yy, xx = np.mgrid[0:size - 2, 0:size] / (size - 1) * 2 - 1
    masks = [
        (np.abs(xx) < 0.8) & (np.abs(yy) < 0.8),
        xx**2 + yy**2 < 0.7,
        (yy > -0.8) & (yy < 0.8) & (np.abs(xx) < (yy + 0.8) / 2),
        np.abs(xx) + np.abs(yy) < 0.85,
        (np.abs(xx) < 0.25) | (np.abs(yy) < 0.25),
    ]
    mask = masks[shape % len(masks)] if shape < len(masks) else (np.abs(xx) < 0.8) & (np.abs(yy) < 0.3 + 0.1 * shape)
    tile = np.full((size - 2, size, 3), 225, dtype=np.uint8)
    tile[mask] = rgb
    return tile
