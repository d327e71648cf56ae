"""GRADER (Ding et al., NeurIPS 2022, Algorithm 1) assembled from TorchRL components.

    python recipes/grader.py                                   # Chemistry, 5 objects, chain, setting I
    python recipes/grader.py env.num_objects=10 env.graph=collider seed=1
    python recipes/grader.py graph_mode=full                   # ablation: a truly full graph
    python recipes/grader.py --multirun seed=0,1,2,3,4          # several seeds

Loop (one TorchRL ``Trainer`` iteration per collected batch of ``env.max_steps`` frames, about
one episode):

1. act in the real env with epsilon-greedy random-shooting MPC in the learned world model
   (uniform actions for the first ``collector.init_random_frames`` transitions);
2. every ``discovery.every_episodes`` finished episodes, re-estimate the causal graph from the
   most recent ``discovery.window`` transitions and update the shared graph in place;
3. fit the world model on the replay buffer (``model.epochs`` passes, at most
   ``model.max_optim_steps`` gradient steps per batch);
4. every ``eval.every_episodes`` episodes, test the greedy planner on the test split.

The run folder (printed at the end) holds ``summary.json``, ``graph.json`` / ``graph.png``
(discovered vs true), ``curves.csv`` / ``curves.png``, ``model.pt`` (the final world model and its
graph; ``recipes/model_errors.py`` replays it), the CSV logs and the W&B (offline) files.
"""
from __future__ import annotations

import json
import logging
import math
import pathlib
import random
import shutil
import subprocess
import sys
import time

import hydra
import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from torchrl.collectors import Collector
from torchrl.data import Bounded, LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import GymEnv, TransformedEnv
from torchrl.record.loggers import CSVLogger, WandbLogger
from torchrl.trainers import ReplayBufferTrainer, Trainer

import grader_envs  # noqa: F401  (registers the grader/ envs)
from torchrl_grader import (
    CausalDiscoveryHook,
    CausalGraph,
    CausalMaskTransform,
    CausalModelEnv,
    CausalWorldModel,
    CausalWorldModelLoss,
    RandomShootingPlanner,
    discover,
)
from torchrl_grader.discovery import CONDITIONING
from torchrl_grader.envs import EventSimilarityBonus, RecordContexts, RoundRobinEnv
from torchrl_grader.envs.model_based import REWARD_TYPES
from torchrl_grader.modules import BeamSearchPlanner, BoundedCEMPlanner, CategoricalCEMPlanner, EpsilonGreedyPlanner
from torchrl_grader.modules.baselines import (
    EnsembleWorldModel,
    ICILWorldModel,
    RGCNWorldModel,
    ScoreWorldModel,
    SoftMaskWorldModel,
)
from torchrl_grader.record import MultiLogger
from torchrl_grader.trainers import EvaluationHook, EventReplayHook, FiniteLossGuard, HardExampleReplayHook, RandomUntilEventsHook, RunCheckpoint, evaluate_success
from torchrl_grader.trainers.checkpoint import TrainerCheckpointer

log = logging.getLogger("grader")

GRAPH_MODES = ("discovered", "full", "true", "offline", "random_policy")
PLANNERS = ("random_shooting", "cem", "beam")
EXPLORE = ("none", "similarity")  # planner.explore: exploration bonus while collecting


def build_world_model(cfg: DictConfig, layout, graph: CausalGraph):
    """The world model of ``cfg.model.kind``. Every kind is a ``NodeWorldModelBase``, so the loss,
    the model env, the planner and the evaluation are the same for every model-based method and
    differences in results come from the model alone. ``gru`` is GRADER's; the others are the
    baselines' (``recipes/config/method/*.yaml`` select them)."""
    kind = cfg.model.kind
    if kind == "gru":
        return CausalWorldModel(layout, graph, hidden_size=cfg.model.hidden_size,
                                instance_pool=cfg.model.get("instance_pool", None))
    if kind in ("ensemble", "rgcn") and cfg.graph_mode not in ("full", "random_policy"):
        # These models read no graph: a discovered or true graph would only be reported, not used.
        raise ValueError(f"model.kind={kind!r} uses no graph; it needs graph_mode=full, got {cfg.graph_mode!r}.")
    if kind == "ensemble":
        return EnsembleWorldModel(layout, hidden_size=cfg.model.hidden_size, num_layers=cfg.model.num_layers,
                                  ensemble_size=cfg.model.ensemble_size)
    if kind == "rgcn":
        return RGCNWorldModel(layout, hidden_size=cfg.model.hidden_size, num_layers=cfg.model.num_layers)
    if kind in ("soft_mask", "score", "icil") and cfg.graph_mode not in ("full", "random_policy"):
        # These models read every source and learn their own structure (or none): a discovered or
        # given graph would be computed and never used.
        raise ValueError(f"model.kind={kind!r} ignores the graph: use graph_mode=full, not {cfg.graph_mode!r}.")
    if kind == "soft_mask":
        return SoftMaskWorldModel(layout, hidden_size=cfg.model.hidden_size, sparsity=cfg.model.sparsity,
                                  mask_init=cfg.model.mask_init, weight_decay=cfg.model.weight_decay)
    if kind == "score":
        return ScoreWorldModel(layout, hidden_size=cfg.model.hidden_size, sparsity=cfg.model.sparsity,
                               mask_init=cfg.model.mask_init, temperature=cfg.model.temperature)
    if kind == "icil":
        return ICILWorldModel(layout, num_envs=cfg.model.num_envs, hidden_size=cfg.model.hidden_size,
                              mine_hidden_size=cfg.model.mine_hidden_size, mine_lr=cfg.model.mine_lr,
                              mi_weight=cfg.model.mi_weight, reconstruction_weight=cfg.model.reconstruction_weight)
    raise ValueError(f"model.kind={kind!r} is not one of {MODEL_KINDS}.")



def build_planner(cfg: DictConfig, model_env):
    """The MPC planner of ``cfg.planner.kind`` on ``model_env`` (shared with the tools that replay
    a run's planner: ``recipes/model_errors.py``, ``benchmarks/model_ceiling.py``)."""
    pc = cfg.planner
    if pc.kind == "beam":
        return BeamSearchPlanner(model_env, pc.horizon, pc.beam_width, gamma=pc.gamma)
    if pc.kind == "cem":  # Gaussian CEM in a Bounded action box (Crash), categorical CEM otherwise
        cls = BoundedCEMPlanner if isinstance(model_env.action_spec, Bounded) else CategoricalCEMPlanner
        return cls(model_env, pc.horizon, pc.num_candidates, gamma=pc.gamma, optim_steps=pc.cem_iterations)
    return RandomShootingPlanner(model_env, pc.horizon, pc.num_candidates, gamma=pc.gamma)


def save_model(path: pathlib.Path, world_model, graph: CausalGraph, train_episodes: int) -> None:
    """The trained world model as the final test uses it: its ``state_dict``, the graph it is
    masked with and the training episodes behind it (``checkpoint.pt`` holds the last *periodic*
    save and is deleted at the end of the run; this file stays, a few MB at most)."""
    torch.save({"world_model": world_model.state_dict(), "graph": graph.adjacency.detach().cpu().clone(),
                "train_episodes": int(train_episodes)}, path)


def load_model(run_dir: pathlib.Path, cfg: DictConfig, layout) -> tuple:
    """``(world_model, graph, train_episodes)`` of a finished run from its ``model.pt`` (see
    :func:`save_model`)."""
    path = pathlib.Path(run_dir) / "model.pt"
    if not path.exists():
        raise FileNotFoundError(f"{path} does not exist: the run has not finished, trains no world model "
                                "(graph_mode=random_policy), or predates model.pt (2026-12-17).")
    saved = torch.load(path, weights_only=True)
    graph = CausalGraph(layout, saved["graph"])
    world_model = build_world_model(cfg, layout, graph)
    world_model.load_state_dict(saved["world_model"])
    return world_model, graph, int(saved["train_episodes"])


MODEL_KINDS = ("gru", "ensemble", "rgcn", "soft_mask", "score", "icil")


def validate(cfg: DictConfig) -> None:
    """Start-up checks with messages naming the key and the allowed values."""
    if cfg.graph_mode is True:  # YAML reads `graph_mode=true` as a boolean
        cfg.graph_mode = "true"
    if cfg.graph_mode not in GRAPH_MODES:
        raise ValueError(f"graph_mode={cfg.graph_mode!r} is not one of {GRAPH_MODES}.")
    if "discovery" in cfg and cfg.discovery.get("oracle_columns", None) and cfg.graph_mode != "discovered":
        raise ValueError(f"discovery.oracle_columns={list(cfg.discovery.oracle_columns)} patches discovered graphs; "
                         f"it needs graph_mode=discovered, got {cfg.graph_mode!r}.")
    if "discovery" in cfg and cfg.discovery.get("hold_parents", None) and cfg.graph_mode != "discovered":
        raise ValueError(f"discovery.hold_parents={list(cfg.discovery.hold_parents)} holds discovered parent sets; "
                         f"it needs graph_mode=discovered, got {cfg.graph_mode!r}.")
    if cfg.model.kind not in MODEL_KINDS:
        raise ValueError(f"model.kind={cfg.model.kind!r} is not one of {MODEL_KINDS}.")
    if cfg.planner.kind not in PLANNERS:
        raise ValueError(f"planner.kind={cfg.planner.kind!r} is not one of {PLANNERS}.")
    if cfg.planner.reward not in REWARD_TYPES:
        raise ValueError(f"planner.reward={cfg.planner.reward!r} is not one of {REWARD_TYPES}.")
    until = cfg.planner.get("random_until_events", 0)
    if isinstance(until, bool) or not isinstance(until, int) or until < 0:
        raise ValueError(f"planner.random_until_events must be an int >= 0 (0: off), got {until!r}.")
    if cfg.planner.explore not in EXPLORE:
        raise ValueError(f"planner.explore={cfg.planner.explore!r} is not one of {EXPLORE}.")
    scale = cfg.planner.explore_scale
    if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not 0.0 <= scale < float("inf"):
        raise ValueError(f"planner.explore_scale must be a finite number >= 0, got {scale!r}.")
    if cfg.train_episodes < 1:
        raise ValueError(f"train_episodes must be >= 1, got {cfg.train_episodes}.")
    if cfg.device != "cpu" and not torch.cuda.is_available() and not str(cfg.device).startswith("cpu"):
        raise ValueError(f"device={cfg.device!r} was asked for, but torch sees no CUDA device.")
    if cfg.discovery.test not in ("conditional", "marginal"):
        raise ValueError(f"discovery.test={cfg.discovery.test!r} is not one of ('conditional', 'marginal').")
    if cfg.discovery.get("conditioning", "target") not in CONDITIONING:
        raise ValueError(f"discovery.conditioning={cfg.discovery.conditioning!r} is not one of {CONDITIONING}.")
    for flag in ("screening", "interactions", "refine", "tied_sources"):
        if not isinstance(cfg.discovery.get(flag, False), bool):
            raise ValueError(f"discovery.{flag} must be true or false, got {cfg.discovery.get(flag)!r}.")
    if not 0.0 < cfg.discovery.eta < 1.0:
        raise ValueError(f"discovery.eta must lie in (0, 1), got {cfg.discovery.eta}.")
    if cfg.env.get("setting") is not None and cfg.env.setting not in ("I", "S", "C"):
        raise ValueError(f"env.setting={cfg.env.setting!r} is not one of ('I', 'S', 'C').")
    positive = {"eval.every_episodes": cfg.eval.every_episodes, "eval.episodes": cfg.eval.episodes,
                "eval.final_episodes": cfg.eval.final_episodes, "model.batch_size": cfg.model.batch_size,
                "model.buffer_size": cfg.model.buffer_size, "model.hidden_size": cfg.model.hidden_size,
                "planner.horizon": cfg.planner.horizon, "planner.num_candidates": cfg.planner.num_candidates,
                "discovery.every_episodes": cfg.discovery.every_episodes, "discovery.window": cfg.discovery.window}
    for key, value in positive.items():
        if not isinstance(value, int) or isinstance(value, bool) or value < 1:
            raise ValueError(f"{key} must be a positive integer, got {value!r}.")
    if not (isinstance(cfg.model.lr, (int, float)) and cfg.model.lr > 0):
        raise ValueError(f"model.lr must be a positive number, got {cfg.model.lr!r}.")
    if not 0.0 <= cfg.planner.epsilon <= 1.0:
        raise ValueError(f"planner.epsilon must lie in [0, 1], got {cfg.planner.epsilon}.")
    if not isinstance(cfg.checkpoint.every_batches, int) or cfg.checkpoint.every_batches < 0:
        raise ValueError(f"checkpoint.every_batches must be an integer >= 0 (0: never), got {cfg.checkpoint.every_batches!r}.")
    if not isinstance(cfg.resume, bool):
        raise ValueError(f"resume must be true or false, got {cfg.resume!r}.")


def set_threads(cfg: DictConfig) -> int:
    """Applies ``cfg.threads``: torch's intra-op threads for this process (``null``: leave torch's
    default, all cores, or ``OMP_NUM_THREADS`` when set). Several runs side by side on a small CPU
    each want ``threads=1``: with the default they oversubscribe the cores and run many times slower
    (measured 10-30x on the 2-core machine, docs/crash.md). Returns the thread count in use."""
    threads = cfg.get("threads")
    if threads is not None:
        if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
            raise ValueError(f"threads must be a positive integer or null (torch's default), got {threads!r}.")
        torch.set_num_threads(threads)
    return torch.get_num_threads()


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def make_env(cfg: DictConfig, split: str, graph: CausalGraph | None, seed: int):
    kwargs = {k: v for k, v in OmegaConf.to_container(cfg.env).items() if k not in ("name", "id", "tag", "description")}
    base = GymEnv(cfg.env.id, split=split, **kwargs)
    base.set_seed(seed)
    return TransformedEnv(base, CausalMaskTransform(graph)) if graph is not None else base


def make_multi_env(cfg: DictConfig, graph: CausalGraph, seed: int):
    """``cfg.model.num_envs`` training environments, episodes assigned round robin and tagged with
    ``"env_index"`` (ICIL). They differ in the env's nuisance factor where it has one (Stack: the
    shape -> colour pairing of the S setting's training goals, ``goal_seed``; the next seeds that
    give a pairing not yet used), otherwise only in their seeds. The test split is unchanged."""
    kwargs = {k: v for k, v in OmegaConf.to_container(cfg.env).items() if k not in ("name", "id", "tag", "description")}
    envs, pairings, goal_seed = [], set(), kwargs.get("goal_seed")
    while len(envs) < cfg.model.num_envs:
        if goal_seed is None:
            envs.append(GymEnv(cfg.env.id, split="train", **kwargs))
            continue
        env = GymEnv(cfg.env.id, split="train", **{**kwargs, "goal_seed": goal_seed})
        goal_seed += 1
        pairing = tuple(env._env.unwrapped.pairing.tolist())
        if pairing in pairings:
            env.close()
            continue
        pairings.add(pairing)
        envs.append(env)
    env = RoundRobinEnv(envs)
    env.set_seed(seed)
    return TransformedEnv(env, CausalMaskTransform(graph))


def make_logger(cfg: DictConfig, run_dir: pathlib.Path) -> MultiLogger:
    """CSV logs and (offline unless ``logger.wandb_mode=online``) W&B files in the run folder."""
    loggers = []
    if cfg.logger.csv:
        loggers.append(CSVLogger(exp_name="csv", log_dir=str(run_dir)))
    if cfg.logger.wandb:
        # A resumed run logs to the same W&B run (its id is kept in the run folder), so the
        # uploaded history is one run, continued at the checkpoint's step.
        id_file = run_dir / "wandb_run_id"
        run_id = id_file.read_text().strip() if cfg.get("resume", False) and id_file.exists() else None
        wandb_logger = WandbLogger(
            exp_name=run_dir.name, offline=cfg.logger.wandb_mode != "online", save_dir=str(run_dir),
            project=cfg.logger.project, config=OmegaConf.to_container(cfg, resolve=True), id=run_id,
        )
        id_file.write_text(wandb_logger.experiment.id)
        loggers.append(wandb_logger)
    return MultiLogger(loggers)


def random_episodes_data(env, episodes: int, max_steps: int):
    """Transitions of ``episodes`` uniform-random episodes (for graph_mode=offline)."""
    trajs = [env.rollout(max_steps, break_when_any_done=True) for _ in range(episodes)]
    return torch.cat(trajs, 0)


# Keys that may differ between a run and its resumption (they do not change what is computed).
RESUME_FREE_KEYS = ("resume", "run_dir", "progress_bar")


def prepare_run_dir(cfg: DictConfig) -> pathlib.Path:
    """Creates the run folder and checks, before any work, that it is writable with room to
    spare; writes ``config.yaml`` and ``versions.json`` (packages, Python, git revision). On
    ``resume=true`` the saved config must equal this one (up to ``RESUME_FREE_KEYS``)."""
    run_dir = pathlib.Path(cfg.run_dir)
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
        probe = run_dir / ".write_test"
        probe.write_bytes(b"x" * 1024)
        probe.unlink()
    except OSError as err:
        raise RuntimeError(f"The run folder {run_dir} is not writable ({err}); choose another with hydra.run.dir=...") from err
    free_mb = shutil.disk_usage(run_dir).free / 2**20
    min_free_mb = OmegaConf.select(cfg, "checkpoint.min_free_mb", default=0)  # recipes without checkpoints: 0
    if free_mb < min_free_mb:
        raise RuntimeError(f"Only {free_mb:.0f} MB free under {run_dir} (checkpoint.min_free_mb={min_free_mb}): "
                           "free some space or choose another run folder.")
    config = OmegaConf.to_container(cfg, resolve=True)
    comparable = {k: v for k, v in config.items() if k not in RESUME_FREE_KEYS}
    saved = run_dir / "config.yaml"
    if cfg.get("resume", False):
        if not saved.exists():
            raise FileNotFoundError(f"resume=true, but {run_dir} holds no config.yaml: nothing to resume.")
        before = {k: v for k, v in OmegaConf.to_container(OmegaConf.load(saved)).items() if k not in RESUME_FREE_KEYS}
        if before != comparable:
            diff = sorted(k for k in set(before) | set(comparable) if before.get(k) != comparable.get(k))
            raise ValueError(f"resume=true with a config that differs from the run's in {diff}; resume with the same "
                             f"overrides (see {saved}).")
    else:
        saved.write_text(OmegaConf.to_yaml(cfg, resolve=True))
        (run_dir / "versions.json").write_text(json.dumps(environment_versions(), indent=1, sort_keys=True))
    return run_dir


def environment_versions() -> dict:
    """Versions of what decides a run's numbers: packages, Python, platform, git revision, and torch's
    thread count (it can change the order of floating-point reductions, and it sets the wall time)."""
    import importlib.metadata as md
    import platform

    pkgs = {}
    for name in ("torchrl_grader", "torch", "torchrl", "tensordict", "numpy", "gymnasium", "minigrid", "highway-env",
                 "scipy", "hydra-core", "wandb"):
        try:
            pkgs[name] = md.version(name)
        except md.PackageNotFoundError:
            pkgs[name] = None
    root = pathlib.Path(__file__).resolve().parents[1]
    try:
        rev = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, timeout=10)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                               capture_output=True, text=True, timeout=10)
        git = {"revision": rev.stdout.strip() or None, "dirty": bool(dirty.stdout.strip()) if rev.returncode == 0 else None}
    except (OSError, subprocess.TimeoutExpired):
        git = {"revision": None, "dirty": None}
    return {"packages": pkgs, "python": platform.python_version(), "platform": platform.platform(), "git": git,
            "torch_threads": torch.get_num_threads()}


def train(cfg: DictConfig) -> dict:
    validate(cfg)
    set_threads(cfg)
    t_start = time.perf_counter()
    run_dir = prepare_run_dir(cfg)
    seed_everything(cfg.seed)
    device = torch.device(cfg.device)

    probe = make_env(cfg, "train", None, cfg.seed)
    base = probe.unwrapped if hasattr(probe, "unwrapped") else probe._env.unwrapped
    layout, true_graph = base.node_layout, base.true_graph
    nominal_graph = getattr(base, "nominal_graph", None)
    goal_nodes = getattr(base, "goal_nodes", None)  # default: the whole state is the goal
    probe.close()

    if cfg.graph_mode == "true":
        graph = true_graph.clone()
    else:
        graph = CausalGraph.full(layout)  # "discovered" starts from no assumption until the first discovery
    if cfg.model.kind == "icil":
        train_env = make_multi_env(cfg, graph, cfg.seed)
    else:
        train_env = make_env(cfg, "train", graph, cfg.seed)
    test_env = make_env(cfg, "test", graph, cfg.seed + 10_000)
    max_steps = cfg.env.max_steps

    logger = make_logger(cfg, run_dir)

    world_model = build_world_model(cfg, layout, graph).to(device)
    model_env = CausalModelEnv(world_model, action_spec=train_env.action_spec, goal_nodes=goal_nodes,
                               reward_type=cfg.planner.reward, device=device)
    planner = build_planner(cfg, model_env)

    if cfg.graph_mode == "random_policy":
        test_policy = None  # env.rollout without a policy takes uniform actions
        history: list[dict] = []
        env_steps = 0
    else:
        if cfg.graph_mode == "offline":
            data = random_episodes_data(train_env, cfg.discovery.offline_episodes, max_steps)
            graph.update_(discover(data, layout, eta=cfg.discovery.eta, test=cfg.discovery.test,
                                   min_samples=cfg.discovery.min_samples, screening=cfg.discovery.screening,
                                   min_informative=cfg.discovery.min_informative,
                                   conditioning=cfg.discovery.get("conditioning", "target"),
                                   interactions=cfg.discovery.get("interactions", False),
                                   refine=cfg.discovery.get("refine", False),
                                   rare_events=cfg.discovery.get("rare_events", None),
                                   rare_slack=float(cfg.discovery.get("rare_slack", 0.0)),
                                   rare_test=cfg.discovery.get("rare_test", "regression"),
                                   min_effect=float(cfg.discovery.get("min_effect", 0.0))))
            log.info("offline graph from %d random transitions: %d edges", data.numel(), graph.num_edges)
        history, env_steps, resumed_wall = run_training(cfg, run_dir, train_env, test_env, world_model, planner, graph,
                                                        true_graph, logger, device)
        save_model(run_dir / "model.pt", world_model, graph, cfg.train_episodes)
        t_start -= resumed_wall
        test_policy = planner

    log.info("final test: %d episodes on the test split", cfg.eval.final_episodes)
    final = evaluate_success(test_env, test_policy, cfg.eval.final_episodes, max_steps=max_steps,
                             progress=_progress_printer(cfg.eval.final_episodes, cfg.progress_bar))
    summary = write_outputs(cfg, run_dir, final, reported_graph(world_model, graph), true_graph, nominal_graph,
                            history, env_steps, time.perf_counter() - t_start)
    finish_run(cfg, run_dir, logger, summary, env_steps, [train_env, test_env])
    return summary


def finish_run(cfg, run_dir: pathlib.Path, logger, summary: dict, env_steps: int, envs) -> None:
    """What every recipe does once ``summary.json`` is written: final scalars, pictures and the
    summary to the loggers, the checkpoint dropped (the summary now marks the run done), envs closed."""
    final = {"final/success_rate": summary["success_rate"]}
    if summary.get("shd") is not None:
        final["final/shd"] = summary["shd"]
    logger.log_metrics(final, step=env_steps)
    for name in ("graph", "curves"):
        if (run_dir / f"{name}.png").exists():
            logger.log_image(f"final/{name}", run_dir / f"{name}.png", step=env_steps)
    logger.log_summary(summary)
    if not cfg.checkpoint.keep:
        (run_dir / "checkpoint.pt").unlink(missing_ok=True)
    logger.shutdown()
    for env in envs:
        env.close()


class EpisodeCounter:
    """Finished training episodes; stops the trainer after ``cfg.train_episodes`` (a trainer
    module, so that it is checkpointed with the rest). Also logs ``time_per_batch_s``, the wall
    time from one collected batch to the next (collection, discovery, optimisation, evaluation)."""

    def __init__(self, trainer, limit: int, extra=None):
        self.trainer, self.limit, self.extra, self.n = trainer, limit, extra, 0
        self._last = time.perf_counter()

    def __call__(self, batch):
        self.n += int(batch.get(("next", "done")).sum())
        if self.n >= self.limit:
            self.trainer.request_stop(f"{self.limit} training episodes done")
        now = time.perf_counter()
        out = {"episodes": float(self.n), "time_per_batch_s": now - self._last, "log_pbar": True}
        self._last = now
        if self.extra is not None:
            out.update(self.extra())  # e.g. the SHD, shown in the progress bar
        return out

    def state_dict(self):
        return {"n": self.n}

    def load_state_dict(self, state):
        self.n = int(state["n"])


def run_training(cfg, run_dir, train_env, test_env, world_model, planner, graph, true_graph, logger, device):
    """Algorithm 1's loop on a TorchRL ``Trainer``; returns the test curve, the environment steps
    and the wall time of the interrupted segments when the run was resumed."""
    max_steps = cfg.env.max_steps
    checkpoint = RunCheckpoint(run_dir / "checkpoint.pt")

    def on_nonfinite(losses, batch):
        path = run_dir / "nonfinite_batch.pt"
        torch.save({"batch": batch.detach().cpu(), "losses": losses.detach().cpu(),
                    "world_model": world_model.state_dict()}, path)
        last = f"the last good checkpoint is {checkpoint.path}" if checkpoint.exists() else "no checkpoint was saved yet"
        return f"The batch, the losses and the model are in {path}; {last}."

    model_loss = CausalWorldModelLoss(world_model)
    loss_module = FiniteLossGuard(model_loss, on_failure=on_nonfinite)
    optimizer = torch.optim.Adam(world_model.param_groups(cfg.model.lr))
    policy = egreedy = EpsilonGreedyPlanner(planner, eps=cfg.planner.epsilon)
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(cfg.model.buffer_size), batch_size=cfg.model.batch_size)
    if cfg.planner.explore == "similarity":
        # Directed exploration of the goal's rare events, while collecting only (not the paper's).
        bonus = EventSimilarityBonus(buffer, graph, planner.env.goal_nodes, scale=float(cfg.planner.explore_scale),
                                     window=cfg.model.buffer_size)
        planner.env.exploration_bonus = bonus
        policy = RecordContexts(policy, bonus)
    total_frames = cfg.train_episodes * max_steps
    collector = Collector(
        train_env, policy, frames_per_batch=cfg.collector.frames_per_batch, total_frames=total_frames,
        init_random_frames=cfg.collector.init_random_frames, device=device,
    )
    trainer = Trainer(
        collector=collector, total_frames=total_frames, frame_skip=1, optim_steps_per_batch=1,
        loss_module=loss_module, optimizer=optimizer, logger=logger, progress_bar=cfg.progress_bar,
        log_interval=0, save_trainer_interval=10**12,
    )
    rb_hook = ReplayBufferTrainer(buffer, batch_size=cfg.model.batch_size)
    rb_hook.register(trainer)  # extend / sample hooks, and the buffer is part of the trainer's state
    event_replay = int(cfg.model.get("event_replay", 0) or 0)
    if event_replay:
        # rare goal events appended to every fitting batch (not the paper's; docs/crash.md)
        EventReplayHook(buffer, world_model.layout, planner.env.goal_nodes, per_batch=event_replay).register(trainer)
    random_until = int(cfg.planner.get("random_until_events", 0) or 0)
    if random_until:
        # uniform random actions until the buffer holds that many goal events (not the paper's; docs/crash.md)
        RandomUntilEventsHook(egreedy, buffer, world_model.layout, planner.env.goal_nodes,
                              min_events=random_until).register(trainer)
    hard_replay = int(cfg.model.get("hard_replay", 0) or 0)
    if hard_replay:
        # each node's worst-fit transitions appended to every fitting batch (not the paper's; docs/crash.md)
        HardExampleReplayHook(buffer, model_loss, per_batch=hard_replay,
                              per_node=int(cfg.model.get("hard_per_node", 16))).register(trainer)

    normalize = bool(cfg.model.get("normalize", False)) and hasattr(world_model, "set_normalization") and any(
        not nd.is_categorical for nd in world_model.layout.state + world_model.layout.action)

    def schedule_epochs():
        # "epochs" passes over the buffer after each batch, capped (the Trainer reads this attribute
        # at the start of every optimisation phase).
        steps = math.ceil(cfg.model.epochs * len(buffer) / cfg.model.batch_size)
        trainer.optim_steps_per_batch = max(1, min(cfg.model.max_optim_steps, steps))
        if normalize and len(buffer) >= 2:
            # continuous nodes: input and residual-output statistics of the whole buffer, refreshed
            # before every fit as data arrive (model.normalize; docs/crash.md)
            data = buffer[:len(buffer)]
            world_model.set_normalization(data["observation"], data["action"], data["next", "observation"])

    trainer.register_op("pre_optim_steps", schedule_epochs)

    discovery = None
    if cfg.graph_mode == "discovered":
        discovery = CausalDiscoveryHook(
            buffer, graph, every_episodes=cfg.discovery.every_episodes, window=cfg.discovery.window,
            eta=cfg.discovery.eta, test=cfg.discovery.test, min_samples=cfg.discovery.min_samples,
            true_graph=true_graph, screening=cfg.discovery.screening,
            min_informative=cfg.discovery.min_informative, on_discovery=lambda g, m: picture(g, m),
            conditioning=cfg.discovery.get("conditioning", "target"),
            interactions=cfg.discovery.get("interactions", False),
            refine=cfg.discovery.get("refine", False),
            rare_events=cfg.discovery.get("rare_events", None),
            rare_pool=cfg.discovery.get("rare_pool", "window"),
            rare_slack=float(cfg.discovery.get("rare_slack", 0.0)),
            rare_test=cfg.discovery.get("rare_test", "regression"),
            min_effect=float(cfg.discovery.get("min_effect", 0.0)),
            oracle_columns=list(cfg.discovery.get("oracle_columns", None) or ()),
            tied_sources=cfg.discovery.get("tied_sources", False),
            hold_parents=list(cfg.discovery.get("hold_parents", None) or ()),
        )
        discovery.register(trainer)

    def picture(g, metrics):
        # Every discovery's graph, as a file in the run folder and as a W&B image.
        k = discovery.num_discoveries
        path = run_dir / "graphs" / f"discovery_{k:03d}.png"
        path.parent.mkdir(exist_ok=True)
        g.save_picture(path, true_graph)
        logger.log_image("discovered_graph", path, step=trainer.collected_frames,
                         caption=f"discovery {k}: SHD {metrics.get('shd', float('nan')):g}")

    def graph_metrics():
        m = reported_graph(world_model, graph).metrics(true_graph)
        return {"shd": float(m["shd"]), "f1": m["f1"]}

    evaluation = EvaluationHook(test_env, planner, every_episodes=cfg.eval.every_episodes,
                                num_episodes=cfg.eval.episodes, max_steps=max_steps, extra=graph_metrics)
    evaluation.register(trainer)

    counter = EpisodeCounter(trainer, cfg.train_episodes, lambda: {"shd": graph_metrics()["shd"]})
    previous_wall = train_with_checkpoints(cfg, run_dir, trainer, collector, counter, [train_env, test_env], graph=graph)
    return evaluation.history, evaluation.env_steps, previous_wall


def train_with_checkpoints(cfg, run_dir, trainer, collector, counter, envs, graph=None) -> float:
    """Registers the episode counter and the checkpointer (last, after every other hook), resumes
    from ``<run_dir>/checkpoint.pt`` when ``cfg.resume``, trains, and returns the wall time of the
    earlier, interrupted segments (0 for a fresh run). Shared by every recipe."""
    trainer.register_module("episode_counter", counter)
    trainer.register_op("pre_steps_log", counter)
    train_env, test_env = envs
    checkpointer = TrainerCheckpointer(trainer, collector, run_dir / "checkpoint.pt",
                                       envs={"train": train_env, "test": test_env}, graph=graph,
                                       every_batches=cfg.checkpoint.every_batches, csv_dir=run_dir / "csv")
    if cfg.resume:
        checkpointer.resume()
    checkpointer.register()
    trainer.train()
    return checkpointer.previous_wall_time


def reported_graph(world_model, graph: CausalGraph) -> CausalGraph:
    """The graph a run is judged by: the model's own structure estimate when it learns one
    (soft-mask models), else the graph the model is masked with."""
    estimate = world_model.graph_estimate()
    return graph if estimate is None else estimate


def _progress_printer(total: int, enabled: bool):
    if not enabled:
        return None
    from tqdm import tqdm

    bar = tqdm(total=total, desc="final test", leave=True, file=sys.stderr)

    def update(done: int, rate: float):
        bar.update(1)
        bar.set_postfix(success=f"{rate:.3f}")
        if done == total:
            bar.close()

    return update


def write_outputs(cfg, run_dir, final, graph, true_graph, nominal_graph, history, env_steps, wall_time, extra=None):
    """Writes ``summary.json`` (with the entries of ``extra``, if any), the graphs and the curves.
    ``graph`` is ``None`` for a method that uses no graph (model-free baselines): no graph metrics
    or files then."""
    summary = {
        "method": cfg.method,
        "env": f"{cfg.env.name}-{cfg.env.setting}",
        "seed": cfg.seed,
        "success_rate": final["success_rate"],
        "success_sem": final["success_sem"],
        "test_episodes": cfg.eval.final_episodes,
        "mean_episode_length": final["episode_length"],
        "env_steps": env_steps,
        "wall_time_s": round(wall_time, 1),
        "config": OmegaConf.to_container(cfg, resolve=False),
    }
    if "graph_mode" in cfg:
        summary["graph_mode"] = cfg.graph_mode
    if graph is not None:
        metrics = graph.metrics(true_graph)
        summary.update({k: metrics[k] for k in ("shd", "precision", "recall", "f1", "accuracy")})
        summary.update(graph_edges=graph.num_edges, true_graph_edges=true_graph.num_edges)
        if nominal_graph is not None:
            summary["shd_nominal"] = graph.metrics(nominal_graph)["shd"]
    summary.update(extra or {})
    for key in RESUME_FREE_KEYS:  # a resumed run's summary equals the uninterrupted run's
        summary["config"].pop(key, None)
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=1, sort_keys=True))
    if graph is not None:
        graph.save_json(run_dir / "graph.json")
        true_graph.save_json(run_dir / "true_graph.json")
        graph.save_picture(run_dir / "graph.png", true_graph)
    if history:
        keys = list(history[0].keys())
        lines = [",".join(keys)] + [",".join(f"{p[k]:g}" for k in keys) for p in history]
        (run_dir / "curves.csv").write_text("\n".join(lines) + "\n")
        _plot_curves(history, run_dir / "curves.png")
    return summary


def _plot_curves(history, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3))
    x = [p["env_steps"] for p in history]
    ax.plot(x, [p["test_success"] for p in history], label="test success")
    ax.set_xlabel("environment steps")
    ax.set_ylabel("test success rate")
    ax.set_ylim(-0.02, 1.02)
    if "shd" in history[0]:
        ax2 = ax.twinx()
        ax2.plot(x, [p["shd"] for p in history], color="tab:red", linestyle="--", label="SHD")
        ax2.set_ylabel("SHD", color="tab:red")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


# Absolute, so that the recipe also runs when its main() is called from another script (a
# relative config_path is resolved against the calling module, which is not this file then).
CONFIG_DIR = str(pathlib.Path(__file__).resolve().parent / "config")


@hydra.main(version_base="1.3", config_path=CONFIG_DIR, config_name="grader")
def main(cfg: DictConfig) -> None:
    summary = train(cfg)
    name = {"grader": "GRADER", "score": "Score"}.get(cfg.method, cfg.method.upper())
    # Which graph the SHD is of: discovered (GRADER), learned by the model (TICSA, Score), or given.
    which = {"discovered": "discovered graph", "offline": "offline-discovered graph"}.get(cfg.graph_mode, "graph")
    if cfg.method in ("ticsa", "score"):
        which = "learned graph"
    print(
        f"\n{name} on {summary['env']} ({cfg.env.description}), graph_mode={cfg.graph_mode}, seed={cfg.seed}\n"
        f"  success rate: {summary['success_rate']:.3f} over {summary['test_episodes']} test episodes\n"
        f"  {which}: SHD {summary['shd']} vs the true graph "
        f"(precision {summary['precision']:.2f}, recall {summary['recall']:.2f}, F1 {summary['f1']:.2f}); "
        f"{summary['graph_edges']} edges\n"
        f"  run folder: {cfg.run_dir}\n"
    )


if __name__ == "__main__":
    main()
