"""Unlock: pick up the key, open the door(s) (GRADER, Sec. 5.1 and Appendix "Environment Design").

Never released by the authors; built here from the paper's description on ``minigrid``: a real
:class:`minigrid.minigrid_env.MiniGridEnv` subclass whose grid, ``Key`` / ``Door`` / ``Wall``
objects, their rules (a key blocks the way and can be carried; a locked door opens when toggled by an
agent carrying the key of its colour, an unlocked door toggles open / closed) and ``rgb_array``
rendering are minigrid's. The action set is the paper's, not minigrid's turn-based one: the agent
moves in four absolute directions, picks up the key from a neighbouring cell and toggles a
neighbouring door (the paper's state has no agent direction, so "in front" is "next to").

Room
    ``size`` x ``size`` free cells (default 4) inside walls; the door(s) sit in the right wall, the
    key and the agent in the room. Moving into the key, a wall or a door is blocked. The default is
    the room of minigrid's own ``MiniGrid-Unlock-v0`` (``room_size=6``: 6 x 6 cells with the walls,
    4 x 4 free), which the paper's state dimension also fits: 110 = 3 x 36 + 2, one-hot positions
    of the agent, the key and the door over a 6 x 6 grid plus a two-valued door status. (Measured:
    with the oracle graph, seed 0, the recipe reaches 93.0 % with ``size=4`` and 27.0 % with
    ``size=5``, where the world model has to learn "next to" for 25 x 25 cell pairs.)

Action (one categorical node, 6 values)
    ``0..3`` move right / down / left / up (minigrid's direction order), ``4`` pick up the key if it
    is in a neighbouring cell, ``5`` toggle the door in the neighbouring wall cell. The paper's text
    lists these six operations; its configuration table says 8 (minigrid's own action set has 7);
    this env follows the text.

State (8 categorical nodes, 36 dims for ``size=4``, 42 for ``size=5``)
    ``agent_x``, ``agent_y`` (``size``), ``key_x``, ``key_y`` (``size + 1``: the last value means
    *held*), and for each of the two door slots ``door{d}_y`` (``size + 1``: the last value means
    *absent*) and ``door{d}_state`` (4: locked, closed, open, absent). The second door slot is always
    in the layout and *absent* when the setting has one door, so the layout, the world model and the
    planner are the same for one and two doors. The paper's state has 110 dims without a description
    of its encoding; this is the smallest factored one-hot encoding of what its text names (agent
    position, key position, door status; plus the door rows, which vary between episodes). The two
    door slots are *tied* in the layout (``NodeLayout(tied=...)``): instances of one node type,
    sharing world-model parameters and discovered parent sets, which is what lets a model that only
    saw one door in training predict the second one at test.

Goal and reward
    Goal nodes ``door0_state``, ``door1_state``: every present door *open* (``desired_goal`` is their
    one-hot target, *absent* for a missing door). Reward 1 and ``terminated`` when reached; at most
    ``max_steps`` (15) steps, then ``truncated``. On the training split the episode goes on after
    the goal is reached (reward 1 only once), because one-door episodes that stop at the opening
    never show an open door's next state (``end_on_success``). Every episode is solvable within
    ``max_steps``: layouts whose upper bound on the shortest plan (Manhattan walks, pick-up,
    toggles) exceeds it are redrawn at reset.

Settings (``setting`` x ``split``)
    ``I``: door row, key cell and agent cell uniform, train = test. ``S``: in training the key is in
    the door's row, at test anywhere. ``C``: one door in training, two at test (both must be opened;
    the one key opens both).

True graph (derived from :meth:`UnlockEnv.batch_transition` by interventions; the pure function is
checked against the minigrid-backed :meth:`step` in the tests)
    ``agent_x/agent_y' <- agent_x, agent_y, key_x, key_y, action`` (the key blocks moves);
    ``key_x/key_y' <- agent_x, agent_y, key_x, key_y, action`` (pick-up next to the key);
    ``door{d}_state' <- agent_x, agent_y, key_x, key_y (held), door{d}_y, door{d}_state, action``;
    ``door{d}_y' <- door{d}_y``.
"""
from __future__ import annotations

import numpy as np
from gymnasium import spaces
from minigrid.core.grid import Grid
from minigrid.core.mission import MissionSpace
from minigrid.core.world_object import Door, Key
from minigrid.minigrid_env import MiniGridEnv

from torchrl_grader.graph import CausalGraph, Node, NodeLayout

from .interventions import intervention_graph

__all__ = ["UnlockEnv", "SETTINGS", "SPLITS"]

SETTINGS = ("I", "S", "C")
SPLITS = ("train", "test")
LOCKED, CLOSED, OPEN, ABSENT = range(4)
_DIR_VEC = np.array([[1, 0], [0, 1], [-1, 0], [0, -1]])  # minigrid: right, down, left, up
_PICKUP, _TOGGLE = 4, 5
_COLOUR = "yellow"


class UnlockEnv(MiniGridEnv):
    """Goal-conditioned Unlock env on minigrid (see the module docstring).

    Args:
        setting (str): ``"I"``, ``"S"`` or ``"C"``.
        split (str): ``"train"`` or ``"test"``.
        size (int): free cells per side of the room. Default 4 (minigrid's Unlock room).
        max_steps (int): episode length limit. Default 15.
        end_on_success (bool, optional): whether reaching the goal ends the episode
            (``terminated``). Default: on the test split only; training episodes go on to
            ``max_steps`` (reward 1 once, ``info["is_success"]`` from then on), so the data shows
            what an open door does next, which a model must know to open a second door at test.
        render_mode (str, optional): ``"rgb_array"``.

    Examples:
        >>> import gymnasium as gym
        >>> import grader_envs
        >>> env = gym.make("grader/Unlock-C-test-v0")
        >>> obs, info = env.reset(seed=0)
        >>> obs["observation"].shape, obs["desired_goal"].shape, env.unwrapped.num_doors
        ((36,), (8,), 2)
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(self, setting: str = "I", split: str = "train", size: int = 4, max_steps: int = 15,
                 end_on_success: bool | None = None, render_mode: str | None = None):
        if setting not in SETTINGS:
            raise ValueError(f"Unknown setting {setting!r} for Unlock; expected one of {SETTINGS}.")
        if split not in SPLITS:
            raise ValueError(f"Unknown split {split!r}; expected one of {SPLITS}.")
        if not isinstance(size, (int, np.integer)) or size < 3:
            raise ValueError(f"size must be an int >= 3, got {size!r}.")
        if not isinstance(max_steps, (int, np.integer)) or max_steps < 1:
            raise ValueError(f"max_steps must be an int >= 1, got {max_steps!r}.")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"Unknown render_mode {render_mode!r}; expected one of {self.metadata['render_modes']}.")
        self.setting, self.split, self.size = setting, split, int(size)
        self.end_on_success = (split == "test") if end_on_success is None else bool(end_on_success)
        self.num_doors = 2 if (setting == "C" and split == "test") else 1
        super().__init__(
            mission_space=MissionSpace(mission_func=lambda: "open the door"),
            width=self.size + 2, height=self.size + 2, max_steps=int(max_steps), see_through_walls=True,
            render_mode=render_mode,
        )
        n = self.size
        self.node_layout = NodeLayout(
            [Node("agent_x", n), Node("agent_y", n), Node("key_x", n + 1), Node("key_y", n + 1),
             Node("door0_y", n + 1), Node("door0_state", 4), Node("door1_y", n + 1), Node("door1_state", 4)],
            [Node("action", 6)],
            # The two door slots are instances of one door type: shared world-model weights and
            # mirrored discovered edges let a model trained with one door open two (setting C).
            tied=[("door0_y", "door1_y"), ("door0_state", "door1_state")],
        )
        self.goal_nodes = ["door0_state", "door1_state"]
        self._sizes = np.array([nd.size for nd in self.node_layout.state])
        self._offsets = np.concatenate([[0], np.cumsum(self._sizes)[:-1]])
        dim = int(self._sizes.sum())
        self.observation_space = spaces.Dict({
            "observation": spaces.Box(0.0, 1.0, (dim,), np.float32),
            "achieved_goal": spaces.Box(0.0, 1.0, (8,), np.float32),
            "desired_goal": spaces.Box(0.0, 1.0, (8,), np.float32),
        })
        self.action_space = spaces.Discrete(6)
        self.true_graph = self.derive_true_graph()
        self._doors: list[Door] = []
        self._door_rows: list[int] = []
        self._key: Key | None = None

    # pure dynamics on node codes -----------------------------------------------------------------
    def batch_transition(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """Next node codes ``[B, 8]`` from codes ``[B, 8]`` and actions ``[B]``.

        The same rules as :meth:`step` (minigrid's objects), on any combination of node values.
        """
        s = np.asarray(states, dtype=np.int64)
        a = np.asarray(actions, dtype=np.int64).reshape(-1)
        n = self.size
        ax, ay, kx, ky = s[:, 0], s[:, 1], s[:, 2], s[:, 3]
        held = (kx == n) & (ky == n)  # both coordinates say "held" (the key_x / key_y nodes carry it together)
        out = s.copy()
        move = a < 4
        vec = _DIR_VEC[np.where(move, a, 0)]
        tx, ty = ax + vec[:, 0], ay + vec[:, 1]
        free = (tx >= 0) & (tx < n) & (ty >= 0) & (ty < n) & ~((tx == kx) & (ty == ky))
        go = move & free
        out[:, 0], out[:, 1] = np.where(go, tx, ax), np.where(go, ty, ay)
        pick = (a == _PICKUP) & ~held & (np.abs(ax - kx) + np.abs(ay - ky) == 1)
        out[:, 2], out[:, 3] = np.where(pick, n, kx), np.where(pick, n, ky)
        toggle = a == _TOGGLE
        for door in range(2):
            dy, st = s[:, 4 + 2 * door], s[:, 5 + 2 * door]
            at = toggle & (st != ABSENT) & (dy < n) & (ax == n - 1) & (ay == dy)
            new = np.where(st == LOCKED, np.where(held, OPEN, LOCKED), np.where(st == OPEN, CLOSED, OPEN))
            out[:, 5 + 2 * door] = np.where(at, new, st)
        return out

    def derive_true_graph(self, contexts: int = 6000, seed: int = 0) -> CausalGraph:
        """Transition graph of :meth:`batch_transition` by interventions: on random contexts (node
        values drawn independently, half of them with the agent next to the key or to a door),
        ``source -> target`` is an edge iff changing the source to some other value changes the
        target's next value somewhere."""
        rng = np.random.default_rng(seed)
        lay, n = self.node_layout, self.size
        s = np.stack([rng.integers(0, nd.size, contexts) for nd in lay.state], 1)
        a = rng.integers(0, 6, contexts)
        half = contexts // 2
        s[:half // 2, 0] = n - 1  # by the door wall, in a door's row
        s[:half // 2, 4] = s[:half // 2, 1]
        s[:half // 2, 6] = s[:half // 2, 1]
        d = _DIR_VEC[rng.integers(0, 4, half - half // 2)]
        s[half // 2:half, 2] = np.clip(s[half // 2:half, 0] + d[:, 0], 0, n - 1)  # key next to the agent
        s[half // 2:half, 3] = np.clip(s[half // 2:half, 1] + d[:, 1], 0, n - 1)
        return intervention_graph(lay, self.batch_transition, s, a[:, None])

    # minigrid world -------------------------------------------------------------------------------
    def _gen_grid(self, width, height):
        rng, n = self.np_random, self.size
        while True:
            rows = rng.choice(n, self.num_doors, replace=False)
            if self.setting == "S" and self.split == "train":
                key = (int(rng.integers(n)), int(rows[0]))
            else:
                key = (int(rng.integers(n)), int(rng.integers(n)))
            agent = (int(rng.integers(n)), int(rng.integers(n)))
            if agent != key and self._plan_bound(agent, key, [int(r) for r in rows]) <= self.max_steps:
                break
        self.grid = Grid(width, height)
        self.grid.wall_rect(0, 0, width, height)
        self._doors, self._door_rows = [], [int(r) for r in rows]
        for r in self._door_rows:
            door = Door(_COLOUR, is_locked=True)
            self.put_obj(door, n + 1, r + 1)
            self._doors.append(door)
        self._key = Key(_COLOUR)
        self.put_obj(self._key, key[0] + 1, key[1] + 1)
        self.agent_pos = (agent[0] + 1, agent[1] + 1)
        self.agent_dir = int(rng.integers(4))
        self.mission = "open the door" if self.num_doors == 1 else "open both doors"

    def _plan_bound(self, agent, key, rows) -> int:
        """Upper bound on the shortest plan: walk to the nearest cell next to the key, pick up, then
        for each door (nearest row first) walk to the cell before it and toggle."""
        n, (kx, ky) = self.size, key
        around = [(x, y) for x, y in ((kx - 1, ky), (kx + 1, ky), (kx, ky - 1), (kx, ky + 1)) if 0 <= x < n and 0 <= y < n]
        p = min(around, key=lambda c: abs(agent[0] - c[0]) + abs(agent[1] - c[1]))
        steps = abs(agent[0] - p[0]) + abs(agent[1] - p[1]) + 1
        for r in sorted(rows, key=lambda r: abs(r - p[1])):
            steps += abs(p[0] - (n - 1)) + abs(p[1] - r) + 1
            p = (n - 1, r)
        return steps

    def expert_action(self) -> int:
        """The next action of a scripted plan (walk next to the key, pick it up, then for each
        closed door walk to the cell before it and toggle). Used by the tests to check that every
        episode is solvable, and as the expert for imitation baselines."""
        n = self.size
        ax, ay, kx, ky = (int(v) for v in self._codes()[:4])

        def toward(target, avoid=None):
            for a, (dx, dy) in enumerate(_DIR_VEC):
                nx, ny = ax + dx, ay + dy
                closer = abs(nx - target[0]) + abs(ny - target[1]) < abs(ax - target[0]) + abs(ay - target[1])
                if closer and (nx, ny) != avoid:
                    return a
            raise RuntimeError("no step towards the target")  # cannot happen in an empty room

        if kx != n:  # the key is on the floor
            around = [(x, y) for x, y in ((kx - 1, ky), (kx + 1, ky), (kx, ky - 1), (kx, ky + 1)) if 0 <= x < n and 0 <= y < n]
            p = min(around, key=lambda c: abs(ax - c[0]) + abs(ay - c[1]))
            return _PICKUP if (ax, ay) == p else toward(p, avoid=(kx, ky))
        closed = [r for r, door in zip(self._door_rows, self._doors) if not door.is_open]
        if not closed:  # goal reached (training episodes go on): wait; pick-up with the key held does nothing
            return _PICKUP
        r = min(closed, key=lambda r: abs(r - ay))
        return _TOGGLE if (ax, ay) == (n - 1, r) else toward((n - 1, r))

    def _codes(self) -> np.ndarray:
        n = self.size
        ax, ay = int(self.agent_pos[0]) - 1, int(self.agent_pos[1]) - 1
        if self.carrying is self._key:
            kx = ky = n
        else:
            kx, ky = int(self._key.cur_pos[0]) - 1, int(self._key.cur_pos[1]) - 1
        codes = [ax, ay, kx, ky]
        for slot in range(2):
            if slot < len(self._doors):
                door = self._doors[slot]
                codes += [self._door_rows[slot], LOCKED if door.is_locked else (OPEN if door.is_open else CLOSED)]
            else:
                codes += [n, ABSENT]
        return np.array(codes, dtype=np.int64)

    def _onehot(self, codes: np.ndarray, offsets, total) -> np.ndarray:
        out = np.zeros(total, dtype=np.float32)
        out[offsets + codes] = 1.0
        return out

    def _obs(self):
        codes = self._codes()
        state = self._onehot(codes, self._offsets, int(self._sizes.sum()))
        achieved = self._onehot(codes[[5, 7]], np.array([0, 4]), 8)
        desired = np.array([OPEN, OPEN if self.num_doors == 2 else ABSENT])
        return {"observation": state, "achieved_goal": achieved, "desired_goal": self._onehot(desired, np.array([0, 4]), 8)}

    def _success(self) -> bool:
        return all(door.is_open for door in self._doors)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super(MiniGridEnv, self).reset(seed=seed)  # gymnasium's seeding; minigrid's reset renders an image we do not need
        self.carrying = None
        self._gen_grid(self.width, self.height)
        self.step_count = 0
        self._succeeded = False
        return self._obs(), {"is_success": False}

    def step(self, action):
        a = np.asarray(action)
        if a.size != 1 or not np.issubdtype(a.dtype, np.integer) or not 0 <= int(a.reshape(-1)[0]) < 6:
            raise ValueError(f"Invalid action {action!r}; expected an int in [0, 6).")
        action = int(a.reshape(-1)[0])
        self.step_count += 1
        n = self.size
        ax, ay = int(self.agent_pos[0]), int(self.agent_pos[1])
        if action < 4:
            self.agent_dir = action  # only drawn: the paper's state has no direction
            fwd = self.front_pos
            cell = self.grid.get(*fwd)
            inside = 1 <= fwd[0] <= n and 1 <= fwd[1] <= n
            if inside and (cell is None or cell.can_overlap()):
                self.agent_pos = tuple(int(v) for v in fwd)
        else:
            for dx, dy in _DIR_VEC:
                pos = (ax + int(dx), ay + int(dy))
                cell = self.grid.get(*pos)
                if action == _PICKUP and cell is not None and cell.can_pickup() and self.carrying is None:
                    self.carrying = cell
                    cell.cur_pos = np.array([-1, -1])
                    self.grid.set(pos[0], pos[1], None)
                    break
                if action == _TOGGLE and isinstance(cell, Door):
                    cell.toggle(self, pos)
                    break
        success = self._success()
        reward = float(success and not self._succeeded)  # once, when the goal is first reached
        self._succeeded |= success
        if self.end_on_success:
            truncated = (not success) and self.step_count >= self.max_steps
            return self._obs(), reward, success, truncated, {"is_success": success}
        return self._obs(), reward, False, self.step_count >= self.max_steps, {"is_success": self._succeeded}

