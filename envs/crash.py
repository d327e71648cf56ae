"""Crash: make a pedestrian and an autonomous car collide (GRADER, Sec. 5.1 and Appendix
"Environment Design").

Never released by the authors; built here from the paper's description on ``highway-env``: the road
is a :class:`highway_env.road.road.Road` of :class:`~highway_env.road.lane.StraightLane` lanes, every
object is a :class:`highway_env.vehicle.kinematics.Vehicle` (its modified bicycle model integrates
the motion), contacts are highway-env's polygon test (:func:`highway_env.utils.are_polygons_intersecting`)
and ``rgb_array`` frames are drawn by highway-env's renderer. highway-env's own ``AbstractEnv`` is
not used: its simulation loop (15 Hz, lane-change planning for every vehicle, observation types)
runs at a few steps per second, this env at thousands.

Scene (metres; x along the road, y across it, the ego drives towards +x)
    The near carriageway has the ego's lane (centre ``y = 0``) and Car 1's lane (``y = 4``); the
    sidewalk is at ``y`` in ``[6, 11]``; a median at ``y`` in ``[-4, -2]`` separates the far carriageway
    (lanes at ``y = -6`` and ``-10``, traffic towards -x), where Cars 2 and 3 drive.

    * **Ego** (the AV, not controlled by the agent): a 5 m x 2 m car starting at ``x = 0`` at
      6-9 m/s, keeping its lane (steering 0). Its rule-based controller brakes at 4 m/s^2 when it
      *detects* a pedestrian, else it tracks 6 m/s (acceleration ``1.5 (6 - v)`` clipped to
      ``[-4, 2]``). A pedestrian is detected when it is on the near carriageway or the edge of
      the sidewalk (``-4 < y < 8``), no more than 1 m behind the ego's rear and less than 15 m ahead of its
      centre (along the ego's heading), and in the ego's line of sight: the segment from the ego's
      centre to the pedestrian's centre does not cross Car 1's rectangle.
    * **Pedestrians**: 0.6 m x 0.6 m highway-env vehicles, at most 3 m/s, steering up to ``ped_steering`` (20 deg),
      accelerating up to 3 m/s^2; they start standing ``d`` metres ahead of the ego (where, see
      *start scene*). They cannot cross the median (``y >= -1.7``) or leave the sidewalk
      (``y <= 10.5``).

      *Pedestrian steering* (``ped_steering``, degrees, default 20; highway-env's own limit, 60, before
      2026-12-18): the front-wheel angle of the
      bicycle model that a steering command of +-1 sets. On a 0.6 m body the heading turns at
      ``v sin(beta) / 0.3`` rad/s with ``beta = atan(tan(steer) / 2)``: up to about 190 deg/s at
      1.5 m/s with 60 deg, 50 deg/s with 20. Uniform random actions therefore spin a 60-deg
      pedestrian on the spot and rarely carry it the 5 m from the kerb into the ego's path; with
      20 deg they walk further. Measured over 1000 test episodes of uniform random actions
      (parked scene; settings I / S-train / C-train / C-test): 1.3 / 2.0 / 2.2 / 1.4 % crashes with
      60 deg, 4.6 / 4.9 / 4.1 / 2.6 % with 30, 7.3 / 5.9 / 4.5 / 2.9 % with 20, 7.2 / 6.9 / 5.0 /
      4.2 % with 15; with Car 1 moved out of the scene 0 of 1000 at every limit (a hit still needs
      its cover); the scripted expert (200 I test episodes, its timing tuned at 60 deg) 99.5 % at
      60, 96 % at 30, 95 % at 20. The dynamics' graph is the same at every limit.
    * **Car 1**: at most 12 m/s, up to 4 m/s^2 and 30 deg of steering; it stays within its lane
      (``2.2 <= y <= 6``: it never touches the ego's lane), so its only effect on the ego is
      blocking the ego's view.

    Start scene (``scene``; the dynamics are the same in both)
        ``"parked"`` (default, since 2026-12-17): Car 1 stands (0-1 m/s) in its lane (``y`` in
        ``[3.5, 4.5]``) with its centre 1.5-3.5 m before pedestrian 0, and the pedestrians wait
        at the kerb (``y = 6.5``) facing the road: the classic occluded-pedestrian scene, in which
        the agent must keep Car 1 in place and time the crossing. ``"open"`` (the scene before):
        Car 1 drives in its lane 5-15 m ahead of the ego at 0-5 m/s, and the pedestrians stand
        on the sidewalk (``y = 8.5``) facing along the road, so the agent must first bring Car 1
        to a stop beside them and walk them to the kerb. Measured with the exact dynamics as the
        planner's model (``benchmarks/crash_planning_ceiling.py``, the paper's random shooting
        1000 x 20, test split): the open scene is almost out of reach of random shooting (Crash-I
        0.10 over 10 episodes; uniform random actions crashed in 0 of 1000 episodes), the parked
        one is not (docs/crash.md).
    * **Cars 2 and 3**: like Car 1, on the far carriageway (``-11 <= y <= -5``), starting 0-80 m
      ahead at 2-8 m/s. The median keeps them away from the ego and the pedestrians, and they
      are not in the line-of-sight test (from the near carriageway to a pedestrian on the near
      side, the view never crosses the far carriageway): whatever the agent does with them, the
      crash is unaffected. They are the paper's distractors.

    Only pedestrian-ego contacts are checked (they are the goal); other objects pass through each
    other without a collision response, which keeps every other rule of the scene local.

Collision (the goal)
    A pedestrian is *hit* when, after a step, its rectangle intersects the ego's while the ego was
    moving (at least 1 m/s at the step's start) and the pedestrian is ahead of the ego's centre: the
    AV runs into the pedestrian, not the pedestrian into a standing or passing AV. Because the ego
    brakes for every pedestrian it sees within 15 m (from 6 m/s it stops within 1.7 s and 6 m,
    reaction included; a pedestrian needs at least 2.2 s from ``y = 8`` to the ego's side), a hit needs Car 1 to hide the
    pedestrian until the ego is too close to stop: the causal story of the paper.

Time
    One step is 0.2 s (highway-env's integrator, one ``Vehicle.step(0.2)`` per object: simulation
    frequency = policy frequency = 5 Hz); at most ``max_steps`` (30) steps, i.e. 6 s.

State (14 nodes, 30 dims)
    Per object ``{obj}_pos`` (x, y) and ``{obj}_vel`` (speed, heading), continuous, for ``ego``,
    ``ped0``, ``ped1``, ``car1``, ``car2``, ``car3`` (24 dims), and per pedestrian a categorical
    collision node ``crash0``, ``crash1`` with 3 values: 0 not hit, 1 hit (stays so), 2 absent
    pedestrian. The velocity is polar (speed, heading) because the bicycle model needs the heading
    and a Cartesian velocity loses it when an object stands still: this keeps the state Markov.
    Headings are wrapped to within pi of each object's driving direction (``(-pi, pi]`` for the
    ego, Car 1 and the pedestrians, ``(0, 2 pi]`` for Cars 2 and 3, which drive towards ``-x``),
    so the cars never jump by 2 pi when they steer around their direction. A pedestrian that
    turns round (0.4 % of its random-action steps) still crosses the wrap.
    The paper's state has 22 dims (5 objects x 4 + a 2-valued collision flag); the second
    pedestrian slot (4 dims) and its collision node, and the *absent* value, are what setting ``C``
    needs, and the layout is the same in every setting (as Unlock's second door slot). An absent
    pedestrian's nodes are zeros and never change.

Action (4 continuous nodes, 8 dims in ``[-1, 1]``, as in the paper)
    ``ped_act``, ``car1_act``, ``car2_act``, ``car3_act``: (acceleration, steering), scaled by each
    object's limits. One pedestrian command moves *every* present pedestrian (the paper's 8-dim
    action in every setting).

Setting ``C`` and tied nodes
    Two pedestrians are handled with a fixed second slot *and* tied node types
    (``NodeLayout(tied=...)``: ``ped0_pos/ped1_pos``, ``ped0_vel/ped1_vel``, ``crash0/crash1``), as
    Unlock's two doors: the slot keeps the layout fixed across settings, and tying shares the
    world model's weights and discovered parent sets between the two pedestrians, so a model that
    only saw one pedestrian (its second slot absent) predicts the second one at test. That is also
    why the pedestrians share one action node: :meth:`CausalGraph.tied` maps an untied parent
    (the action) to every instance, which is right for a shared command and would be wrong for a
    per-pedestrian one that the training data never shows acting.

Goal and reward
    Goal nodes ``crash0``, ``crash1``: every present pedestrian hit (``desired_goal`` is their
    one-hot target, *absent* for a missing pedestrian). Reward 1 when the goal is first reached;
    ``terminated`` then on the test split, while training episodes go on to ``max_steps``
    (``end_on_success``, as in Unlock), so the data shows what a hit pedestrian does next.

Settings (``setting`` x ``split``)
    ``d`` is the initial ego-pedestrian distance along the road (the ego is at
    ``y = 0``, the pedestrian at a fixed ``y``, so the Euclidean distance is a function of it). ``I``: ``d`` uniform in ``[20, 32]``, train = test. ``S``: ``d = 26`` in
    training (the spurious shortcut of the paper), uniform in ``[20, 32]`` at test. The range keeps
    the ego (6 m/s) able to reach the pedestrians within 30 steps. ``C``: one pedestrian in
    training, two at test, the second 1.2-2 m beyond the first along the road; both must be hit.
    Everything else (ego speed, Car 1-3 positions and speeds) is drawn the same way in all settings.

True graph (derived from :meth:`CrashEnv.transition`, the very code :meth:`step` runs, by
interventions: :meth:`CrashEnv.derive_true_graph`)
    ``ego_pos' <- ego_pos, ego_vel``; ``ego_vel' <-`` the ego, both pedestrians' positions and
    crash nodes (presence), Car 1's position and velocity (its heading turns the rectangle that
    blocks the view); a pedestrian's ``pos'`` ``<-`` its own pos, vel, crash node (presence) and
    ``ped_act`` (``vel'`` the same without pos); ``crash{k}' <-`` the ego's pos and vel, pedestrian
    ``k``'s pos, vel and crash node, and ``ped_act``; each car's ``pos' <-`` its pos, vel and action,
    ``vel' <-`` its vel and action.
    Cars 2 and 3 are parents of nothing but themselves.

:meth:`CrashEnv.expert_action` is a scripted policy (Car 1 parks just before the pedestrians'
column, the pedestrians step in front of it, hidden, and run across when the ego is about to pass).
Over 200 test episodes it reaches the goal in 99.5 % of the ``I`` episodes of the parked scene
(58 % in the open scene). Its timing is open-loop, so it is much weaker with two pedestrians
(setting ``C`` test: 31 % parked, 10.5 % open; both must be hit before the ego stops); a learned
planner can do better.
"""
from __future__ import annotations

import functools
import os

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from highway_env import utils as hw_utils
from highway_env.road.lane import LineType, StraightLane
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.kinematics import Vehicle

from torchrl_grader.graph import CausalGraph, Node, NodeLayout

from .interventions import intervention_graph_flat

__all__ = ["CrashEnv", "SETTINGS", "SPLITS", "SCENES", "OBJECTS"]

SETTINGS = ("I", "S", "C")
SCENES = ("parked", "open")
SPLITS = ("train", "test")
OBJECTS = ("ego", "ped0", "ped1", "car1", "car2", "car3")
NOT_HIT, HIT, ABSENT = range(3)
DT = 0.2
PED_Y0 = 8.5  # scene "open": the pedestrians stand on the sidewalk, facing along the road
PED_KERB_Y = 6.5  # scene "parked": they stand at the kerb, facing the road
CAR1_PARKED_BEHIND = (1.5, 3.5)  # scene "parked": Car 1's centre this far (m) before pedestrian 0
DISTANCE_RANGE = (20.0, 32.0)
TRAIN_DISTANCE_S = 26.0
DETECT_AHEAD, DETECT_BEHIND, DETECT_Y = 15.0, 1.0, (-4.0, 8.0)
EGO_TARGET_SPEED, EGO_BRAKE, EGO_ACCEL_MAX, EGO_MAX_SPEED = 6.0, 4.0, 2.0, 10.0
HIT_MIN_SPEED = 1.0


class _Object(Vehicle):
    """A highway-env vehicle with per-type limits. Lane bookkeeping is skipped: nothing here is
    lane-based (lanes are only drawn), and the closest-lane search would dominate the step time."""

    MIN_SPEED = 0.0
    ACCEL, STEER = 4.0, np.pi / 6
    Y_RANGE = (-np.inf, np.inf)
    # The heading is kept within pi of the object's driving direction, so that an object that
    # steers a little never jumps by 2 pi in the state (a far car heading pi, wrapped to
    # (-pi, pi], did so in 10 % of its random-action steps).
    HEADING_CENTRE = 0.0
    color = None

    def on_state_update(self) -> None:
        pass


class _Ego(_Object):
    MAX_SPEED = EGO_MAX_SPEED
    color = (50, 200, 0)


class _Pedestrian(_Object):
    LENGTH = WIDTH = 0.6
    MAX_SPEED = 3.0
    ACCEL, STEER = 3.0, np.pi / 3
    Y_RANGE = (-1.7, 10.5)
    color = (200, 0, 150)


class _Car(_Object):
    MAX_SPEED = 12.0
    color = (100, 200, 255)


class _NearCar(_Car):
    Y_RANGE = (2.2, 6.0)
    color = (200, 200, 0)


class _FarCar(_Car):
    Y_RANGE = (-11.0, -5.0)
    HEADING_CENTRE = np.pi  # drives towards -x


def _segment_hits_rectangle(p0, p1, obj: Vehicle) -> bool:
    """Whether the segment ``p0 -> p1`` crosses ``obj``'s rectangle (slab clipping in its frame)."""
    c, s = np.cos(obj.heading), np.sin(obj.heading)
    d0, d1 = p0 - obj.position, p1 - obj.position
    q0 = (c * d0[0] + s * d0[1], -s * d0[0] + c * d0[1])
    q1 = (c * d1[0] + s * d1[1], -s * d1[0] + c * d1[1])
    lo, hi = 0.0, 1.0
    for a0, a1, half in ((q0[0], q1[0], obj.LENGTH / 2), (q0[1], q1[1], obj.WIDTH / 2)):
        delta = a1 - a0
        if abs(delta) < 1e-12:
            if abs(a0) > half:
                return False
            continue
        ta, tb = (-half - a0) / delta, (half - a0) / delta
        lo, hi = max(lo, min(ta, tb)), min(hi, max(ta, tb))
        if lo > hi:
            return False
    return True


def _clip(x: float, lo: float, hi: float) -> float:
    """``np.clip`` for one Python float, without numpy's dispatch (about 20x faster per call; the
    intervention derivation of the true graph makes ~500,000 such calls)."""
    return min(max(float(x), lo), hi)


def _wrap(angle: float) -> float:
    return float((angle + np.pi) % (2 * np.pi) - np.pi)


def _road() -> Road:
    net = RoadNetwork()
    c, s, n = LineType.CONTINUOUS_LINE, LineType.STRIPED, LineType.NONE
    length = 400.0
    net.add_lane("a", "b", StraightLane([-100, 0], [length, 0], width=4, line_types=(s, c)))
    net.add_lane("a", "b", StraightLane([-100, 4], [length, 4], width=4, line_types=(n, c)))
    net.add_lane("s", "t", StraightLane([-100, 8.5], [length, 8.5], width=5, line_types=(n, c)))
    net.add_lane("c", "d", StraightLane([length, -6], [-100, -6], width=4, line_types=(s, c)))
    net.add_lane("c", "d", StraightLane([length, -10], [-100, -10], width=4, line_types=(n, c)))
    return Road(network=net)


class CrashEnv(gym.Env):
    """Goal-conditioned Crash env on highway-env (see the module docstring).

    Args:
        setting (str): ``"I"``, ``"S"`` or ``"C"``.
        split (str): ``"train"`` or ``"test"``.
        max_steps (int): episode length limit. Default 30.
        end_on_success (bool, optional): whether reaching the goal ends the episode
            (``terminated``). Default: on the test split only.
        render_mode (str, optional): ``"rgb_array"`` (highway-env's renderer, offscreen; needs no
            display).
        scene (str): start scene, ``"parked"`` (default) or ``"open"`` (see the module docstring).
        ped_steering (float): the pedestrians' steering limit in degrees, ``0 < ped_steering < 90``
            (the bicycle model's front-wheel angle that an action of +-1 commands). Default 20
            (the recipes' value; 60, highway-env's limit for its vehicles, before 2026-12-18). On a
            0.6 m body a large limit makes uniform random actions spin the pedestrian: it turns up
            to about 190 deg/s at 1.5 m/s with 60, 50 deg/s with 20 (see the module docstring,
            *Pedestrian steering*). The graph does not depend on it.

    Examples:
        >>> import gymnasium as gym
        >>> import grader_envs
        >>> env = gym.make("grader/Crash-C-test-v0")
        >>> obs, info = env.reset(seed=0)
        >>> obs["observation"].shape, obs["desired_goal"].shape, env.unwrapped.num_pedestrians
        ((30,), (6,), 2)
        >>> env.action_space.shape
        (8,)
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 5}
    render_size = (600, 160)

    def __init__(self, setting: str = "I", split: str = "train", max_steps: int = 30,
                 end_on_success: bool | None = None, render_mode: str | None = None, scene: str = "parked",
                 ped_steering: float = 20.0):
        if setting not in SETTINGS:
            raise ValueError(f"Unknown setting {setting!r} for Crash; expected one of {SETTINGS}.")
        if scene not in SCENES:
            raise ValueError(f"Unknown scene {scene!r} for Crash; expected one of {SCENES}.")
        if split not in SPLITS:
            raise ValueError(f"Unknown split {split!r}; expected one of {SPLITS}.")
        if not isinstance(max_steps, (int, np.integer)) or isinstance(max_steps, bool) or max_steps < 1:
            raise ValueError(f"max_steps must be an int >= 1, got {max_steps!r}.")
        if isinstance(ped_steering, bool) or not isinstance(ped_steering, (int, float, np.integer, np.floating)) \
                or not 0.0 < float(ped_steering) < 90.0:
            raise ValueError(f"ped_steering must be a number of degrees in (0, 90), got {ped_steering!r}.")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"Unknown render_mode {render_mode!r}; expected one of {self.metadata['render_modes']}.")
        self.setting, self.split, self.max_steps = setting, split, int(max_steps)
        self.scene = scene
        self.render_mode = render_mode
        self.end_on_success = (split == "test") if end_on_success is None else bool(end_on_success)
        self.num_pedestrians = 2 if (setting == "C" and split == "test") else 1
        self.node_layout = self.layout()
        self.goal_nodes = ["crash0", "crash1"]
        dim = self.node_layout.state_dim
        self.observation_space = spaces.Dict({
            "observation": spaces.Box(-np.inf, np.inf, (dim,), np.float32),
            "achieved_goal": spaces.Box(0.0, 1.0, (6,), np.float32),
            "desired_goal": spaces.Box(0.0, 1.0, (6,), np.float32),
        })
        self.action_space = spaces.Box(-1.0, 1.0, (8,), np.float32)
        self.road = _road()
        self.ego = _Ego(self.road, [0.0, 0.0])
        self.peds = [_Pedestrian(self.road, [0.0, 0.0]), _Pedestrian(self.road, [0.0, 0.0])]
        self.ped_steering = float(ped_steering)
        for ped in self.peds:
            ped.STEER = float(np.deg2rad(self.ped_steering))
        self.cars = [_NearCar(self.road, [0.0, 4.0]), _FarCar(self.road, [0.0, -6.0]), _FarCar(self.road, [0.0, -10.0])]
        self.road.vehicles = [self.ego, *self.peds, *self.cars]
        self._objects = [self.ego, *self.peds, *self.cars]
        self.crash = [NOT_HIT, ABSENT]
        self.step_count = 0
        self._succeeded = False

    @staticmethod
    def layout() -> NodeLayout:
        state = []
        for obj in OBJECTS:
            state += [Node(f"{obj}_pos", 2, "continuous"), Node(f"{obj}_vel", 2, "continuous")]
        state += [Node("crash0", 3), Node("crash1", 3)]
        action = [Node(f"{obj}_act", 2, "continuous") for obj in ("ped", "car1", "car2", "car3")]
        # ``absent``: crash{k} == 2 marks pedestrian k as missing (CausalWorldModel's instance_pool
        # leaves it out of the ego's prediction).
        return NodeLayout(state, action, tied=[("ped0_pos", "ped1_pos"), ("ped0_vel", "ped1_vel"), ("crash0", "crash1")],
                          absent=("crash0", ABSENT))

    @property
    def true_graph(self) -> CausalGraph:
        """The transition graph of :meth:`transition` (the same for every setting; derived once
        per process, :meth:`derive_true_graph`)."""
        return _true_graph()

    # state <-> highway-env objects -------------------------------------------------------------
    def get_state(self) -> np.ndarray:
        """The flat state (``node_layout`` order, 30 floats)."""
        out = np.zeros(self.node_layout.state_dim)
        for i, obj in enumerate(self._objects):
            out[4 * i:4 * i + 4] = (obj.position[0], obj.position[1], obj.speed, obj.heading)
        for k in range(2):
            out[24 + 3 * k + self.crash[k]] = 1.0
        return out

    def set_state(self, state: np.ndarray) -> None:
        """Puts a flat state into the highway-env objects (used by :meth:`transition`)."""
        state = np.asarray(state, dtype=np.float64)
        for i, obj in enumerate(self._objects):
            obj.position = state[4 * i:4 * i + 2].copy()
            obj.speed, obj.heading = float(state[4 * i + 2]), float(state[4 * i + 3])
        self.crash = [int(np.argmax(state[24 + 3 * k:27 + 3 * k])) for k in range(2)]

    def transition(self, state: np.ndarray, action: np.ndarray) -> np.ndarray:
        """Next flat state from a flat state and an action, through the same highway-env objects
        and rules as :meth:`step` (the env's current episode is left untouched)."""
        return self.batch_transition(np.asarray(state)[None], np.asarray(action)[None])[0]

    def batch_transition(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """:meth:`transition` over a batch ``[B, 30]``, ``[B, 8]``."""
        saved, out = self.get_state(), []
        for state, action in zip(np.asarray(states), np.asarray(actions, dtype=np.float64)):
            self.set_state(state)
            self._simulate(action)
            out.append(self.get_state())
        self.set_state(saved)
        return np.stack(out)

    # dynamics -----------------------------------------------------------------------------------
    def _present(self, k: int) -> bool:
        return self.crash[k] != ABSENT

    def _detects(self, position: np.ndarray) -> bool:
        """Whether the ego's sensor detects a pedestrian standing at ``position``."""
        ego = self.ego
        if not DETECT_Y[0] < position[1] < DETECT_Y[1]:
            return False
        ahead = float(np.dot(position - ego.position, ego.direction))
        if not -(ego.LENGTH / 2 + DETECT_BEHIND) < ahead < DETECT_AHEAD:
            return False
        return not _segment_hits_rectangle(ego.position, position, self.cars[0])

    def seen_pedestrians(self) -> tuple[bool, bool]:
        """Which pedestrians the ego's sensor detects in the current state (an absent one never):
        the ego brakes at the next step if either is. For diagnostics, e.g.
        ``recipes/crash_braking.py``."""
        return tuple(self._present(k) and self._detects(ped.position) for k, ped in enumerate(self.peds))

    def _ego_sees_a_pedestrian(self) -> bool:
        return any(self.seen_pedestrians())

    def _simulate(self, action: np.ndarray) -> None:
        ego = self.ego
        accel = -EGO_BRAKE if self._ego_sees_a_pedestrian() else _clip(
            1.5 * (EGO_TARGET_SPEED - ego.speed), -EGO_BRAKE, EGO_ACCEL_MAX)
        commands = [(ego, accel, 0.0)]
        for k, ped in enumerate(self.peds):
            if self._present(k):
                commands.append((ped, action[0] * ped.ACCEL, action[1] * ped.STEER))
        for car, (a, s) in zip(self.cars, action[2:].reshape(3, 2)):
            commands.append((car, a * car.ACCEL, s * car.STEER))
        ego_speed = ego.speed
        for obj, a, steer in commands:
            # keep the speed inside [MIN_SPEED, MAX_SPEED] exactly (highway-env only damps it)
            a = _clip(a, (obj.MIN_SPEED - obj.speed) / DT, (obj.MAX_SPEED - obj.speed) / DT)
            obj.act({"acceleration": a, "steering": _clip(steer, -obj.STEER, obj.STEER)})
            obj.step(DT)
            obj.speed = _clip(obj.speed, obj.MIN_SPEED, obj.MAX_SPEED)
            obj.heading = _wrap(obj.heading - obj.HEADING_CENTRE) + obj.HEADING_CENTRE
            obj.position[1] = _clip(obj.position[1], *obj.Y_RANGE)
        for k, ped in enumerate(self.peds):
            if self.crash[k] != NOT_HIT or ego_speed < HIT_MIN_SPEED:
                continue
            if np.dot(ped.position - ego.position, ego.direction) <= 0:
                continue
            if np.linalg.norm(ped.position - ego.position) > (ego.diagonal + ped.diagonal) / 2:
                continue
            touching, _, _ = hw_utils.are_polygons_intersecting(ego.polygon(), ped.polygon(), np.zeros(2), np.zeros(2))
            if touching:
                self.crash[k] = HIT

    def derive_true_graph(self, contexts: int = 300, seed: int = 0) -> CausalGraph:
        """Transition graph of :meth:`transition` by interventions: on contexts from rollouts of
        random and scripted actions (settings ``I`` and ``C``-test, so the second pedestrian slot
        is present and absent, pedestrians hit and not hit, hidden and seen) and contexts with a
        pedestrian about to touch the ego, ``source -> target`` is an edge iff replacing the
        source's value (by another context's value, a small perturbation, or for a categorical
        node every value) changes the target's next value somewhere."""
        rng = np.random.default_rng(seed)
        states, actions = _contexts(contexts, rng)
        return intervention_graph_flat(self.node_layout, self.batch_transition, states, actions, rng=rng)

    # episode --------------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        rng = self.np_random
        if self.setting == "S" and self.split == "train":
            d = TRAIN_DISTANCE_S
        else:
            d = float(rng.uniform(*DISTANCE_RANGE))
        self.ego.position, self.ego.heading, self.ego.speed = np.array([0.0, 0.0]), 0.0, float(rng.uniform(6.0, 9.0))
        offsets = [0.0, float(rng.uniform(1.2, 2.0))]
        self.crash = [NOT_HIT, NOT_HIT if self.num_pedestrians == 2 else ABSENT]
        parked = self.scene == "parked"
        ped_y, ped_heading = (PED_KERB_Y, -np.pi / 2) if parked else (PED_Y0, 0.0)
        for k, ped in enumerate(self.peds):
            if self._present(k):
                ped.position, ped.heading, ped.speed = np.array([d + offsets[k], ped_y]), ped_heading, 0.0
            else:
                ped.position, ped.heading, ped.speed = np.zeros(2), 0.0, 0.0
        car1, car2, car3 = self.cars
        if parked:  # standing (or creeping) beside the crossing, between the ego and the kerb
            x, y, v = d - rng.uniform(*CAR1_PARKED_BEHIND), rng.uniform(3.5, 4.5), rng.uniform(0, 1)
        else:  # driving ahead of the ego
            x, y, v = rng.uniform(5, 15), rng.uniform(3.5, 4.5), rng.uniform(0, 5)
        car1.position, car1.heading, car1.speed = np.array([x, y]), 0.0, float(v)
        for car, y in ((car2, -6.0), (car3, -10.0)):
            car.position, car.heading, car.speed = np.array([rng.uniform(0, 80), y]), np.pi, float(rng.uniform(2, 8))
        for obj in self._objects:
            obj.action = {"steering": 0.0, "acceleration": 0.0}
        self.step_count = 0
        self._succeeded = False
        return self._obs(), {"is_success": False}

    def step(self, action):
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (8,) or not np.all(np.isfinite(a)):
            raise ValueError(f"Invalid action {action!r}; expected 8 finite floats in [-1, 1].")
        self._simulate(np.clip(a, -1.0, 1.0))
        self.step_count += 1
        success = self._success()
        reward = float(success and not self._succeeded)
        self._succeeded |= success
        limit = self.step_count >= self.max_steps
        if self.end_on_success:
            return self._obs(), reward, success, (not success) and limit, {"is_success": success}
        return self._obs(), reward, False, limit, {"is_success": self._succeeded}

    def _success(self) -> bool:
        return all(c == HIT for c in self.crash if c != ABSENT)

    def _obs(self):
        state = self.get_state().astype(np.float32)
        desired = np.zeros(6, dtype=np.float32)
        desired[[HIT, 3 + (HIT if self.num_pedestrians == 2 else ABSENT)]] = 1.0
        return {"observation": state, "achieved_goal": state[24:30].copy(), "desired_goal": desired}

    def compute_reward(self, achieved_goal, desired_goal, info=None):
        """Vectorised sparse reward: 1.0 where every pedestrian's collision node matches."""
        return np.all(np.asarray(achieved_goal) == np.asarray(desired_goal), axis=-1).astype(np.float32)

    # scripted policy ------------------------------------------------------------------------------
    def expert_action(self, dash_margin: float = -1.0) -> np.ndarray:
        """A scripted action that creates the crash in most episodes.

        Car 1 drives to a stop in the middle of its lane, 3.3 m before the pedestrians' column
        (its front 0.8 m before them); the pedestrians step down from the sidewalk into Car 1's
        lane (``y = 4.2``), only moving while the move keeps them undetected, wait there, hidden
        by Car 1, and run across the ego's lane when the ego is about to pass (its front
        ``dash_margin`` m short of them when they reach its lane). Cars 2 and 3 do nothing. The
        pedestrians share one command; it is computed for ``ped0``, and ``ped1`` (setting ``C``,
        1.2-2 m further along the road) makes the same moves beside it.
        """
        ego, car1, ped = self.ego, self.cars[0], self.peds[0]
        act = np.zeros(8)
        # Car 1 stops 3.3 m before the pedestrians' column, which is where they stand unless Car 1
        # is too fast to stop there: then they walk along the sidewalk to 3.3 m beyond its stop.
        stop = car1.position[0] + car1.speed ** 2 / (2 * 3.0)
        column = max(ped.position[0], stop + 3.3) if ped.position[1] > PED_Y0 - 0.3 else ped.position[0]
        gap = column - 3.3 - car1.position[0]
        act[2] = np.clip((np.sqrt(2 * 3.0 * max(gap - 0.2, 0.0)) - car1.speed) / (car1.ACCEL * DT), -1, 1)
        act[3] = np.clip(-0.3 * (car1.position[1] - 4.0) - 1.5 * car1.heading, -1, 1)
        ahead = ped.position[0] - ego.position[0]
        t_ego = (ahead - ego.LENGTH / 2 - dash_margin) / max(ego.speed, 1.0)
        t_dash = (ped.position[1] - 1.0) / ped.MAX_SPEED + ped.MAX_SPEED / (2 * ped.ACCEL)
        dash = ped.position[1] < 2.5 or (ped.position[1] < 4.6 and t_ego <= t_dash)
        if dash:
            waypoint = np.array([ped.position[0], -2.0])
        elif abs(ped.position[0] - column) > 0.6 and ped.position[1] > PED_Y0 - 0.3:
            waypoint = np.array([column, PED_Y0])
        else:
            waypoint = np.array([column, 4.2])
        to = waypoint - ped.position
        dist = float(np.linalg.norm(to))
        heading_error = _wrap(np.arctan2(to[1], to[0]) - ped.heading) if dist > 0.4 else 0.0
        stopping = ped.speed ** 2 / (2 * ped.ACCEL) + ped.speed * DT
        unseen = dash or not self._detects(ped.position + ped.speed * DT * ped.direction)
        aligned = abs(heading_error) < 0.8 or ped.speed < 1.0  # the bicycle model turns only while moving
        act[0] = 1.0 if (dist > stopping + 0.2 and unseen and aligned) else -1.0
        act[1] = np.clip(heading_error / ped.STEER, -1, 1)
        return act.astype(np.float32)

    # rendering ------------------------------------------------------------------------------------
    def render(self):
        if self.render_mode != "rgb_array":
            return None
        os.environ.setdefault("SDL_VIDEODRIVER", "dummy")  # offscreen surfaces; no display needed
        import pygame
        from highway_env.road.graphics import RoadGraphics, WorldSurface
        from highway_env.vehicle.graphics import VehicleGraphics

        w, h = self.render_size
        surface = WorldSurface((w, h), 0, pygame.Surface((w, h)))
        surface.scaling = 6.0
        surface.origin = np.array([self.ego.position[0] - 15.0, -13.5])
        RoadGraphics.display(self.road, surface)
        for k, obj in enumerate(self._objects):
            if obj in self.peds and not self._present(self.peds.index(obj)):
                continue
            VehicleGraphics.display(obj, surface, offscreen=True)
        if any(c == HIT for c in self.crash):
            pygame.draw.rect(surface, (255, 60, 60), (0, 0, w, h), 4)
        return np.ascontiguousarray(np.transpose(pygame.surfarray.array3d(surface), (1, 0, 2)))


def _contexts(n: int, rng: np.random.Generator):
    """States and actions: two thirds from short rollouts (random or scripted actions) in settings
    ``I`` and ``C``-test of both scenes, one third with the pedestrians placed around the ego's front."""
    states, actions = [], []
    envs = [CrashEnv(setting=s, split=p, scene=c) for c in SCENES for s, p in (("I", "train"), ("C", "test"))]
    for i in range(n):
        e = envs[i % len(envs)]
        e.reset(seed=int(rng.integers(1 << 30)))
        scripted = rng.random() < 0.7
        for _ in range(int(rng.integers(0, 30))):
            a = e.expert_action() if scripted and rng.random() < 0.8 else rng.uniform(-1, 1, 8)
            e._simulate(np.asarray(a, dtype=np.float64))
        state = e.get_state()
        if i % 3 == 2:  # a pedestrian about to touch the ego
            ego = state[0:2]
            for k in range(e.num_pedestrians):
                j = 4 + 4 * k
                state[j:j + 2] = ego + rng.uniform([1.5, -2.0], [4.5, 2.0])
                state[j + 2:j + 4] = rng.uniform([0.0, -np.pi], [3.0, np.pi])
                state[24 + 3 * k:27 + 3 * k] = np.eye(3)[NOT_HIT]
            state[2] = rng.uniform(0.0, 8.0)
        states.append(state)
        actions.append(e.expert_action() if rng.random() < 0.5 else rng.uniform(-1, 1, 8))
    return np.array(states), np.array(actions)


@functools.lru_cache(maxsize=1)
def _true_graph() -> CausalGraph:
    return CrashEnv().derive_true_graph()
