"""ICIN (Nair et al. 2019) as the paper's baseline: DAgger with a policy that reads the true graph.

    python recipes/icin.py                                   # Chemistry, 5 objects, chain, setting I
    python recipes/icin.py env=stack env.setting=S seed=1    # the paper's Stack hyper-parameters
    python recipes/icin.py env=crash                         # continuous actions (MSE imitation)

The policy (:class:`~torchrl_grader.modules.icin.ICINPolicy`) reads ``observation``,
``desired_goal`` and the env's true causal graph, which :class:`~torchrl_grader.CausalMaskTransform`
writes into every tensordict. The expert is the env's scripted ``expert_action()``.

DAgger (Ross et al. 2011), one TorchRL ``Trainer`` iteration per DAgger iteration ``i`` (a
collector batch of ``dagger.iteration_episodes * env.max_steps`` frames):

1. roll out the mixture ``pi_i = beta_i expert + (1 - beta_i) learner``, drawn per step, with
   ``beta_i = dagger.beta_decay ** i`` (iteration 0 is the pure expert, later ones are mostly the
   learner, so the data come to cover the states the learner itself reaches);
2. label every visited state with the expert's action (whoever acted) and aggregate it into the
   replay buffer (``icin.buffer_size``, the paper's; the oldest labels leave first);
3. train by cross-entropy (one head per action component) or MSE (continuous actions) for
   ``icin.epochs`` passes over the buffer, at most ``icin.max_optim_steps`` gradient steps;
4. every ``eval.every_episodes`` episodes, test the learner alone on the test split.

Training stops after ``train_episodes`` finished episodes. The run folder holds ``summary.json``
(``shd`` is 0: the graph is given), ``graph.json`` / ``graph.png`` (the true graph),
``curves.csv`` / ``curves.png``, the CSV logs and the W&B (offline) files.
"""
from __future__ import annotations

import logging
import math
import pathlib
import sys
import time

import hydra
import torch
from omegaconf import DictConfig
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.trainers import ReplayBufferTrainer, Trainer

# Recipes are scripts, not a package: share grader.py's env, logging and output helpers.
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from grader import (  # noqa: E402
    EpisodeCounter, _progress_printer, finish_run, make_env, make_logger, prepare_run_dir, seed_everything,
    set_threads, train_with_checkpoints, write_outputs,
)

from torchrl_grader.modules.icin import DAggerPolicy, ExpertPolicy, ICINPolicy  # noqa: E402
from torchrl_grader.objectives.imitation import ImitationLoss  # noqa: E402
from torchrl_grader.trainers import EvaluationHook, evaluate_success  # noqa: E402

log = logging.getLogger("icin")


def validate(cfg: DictConfig) -> None:
    """Start-up checks with messages naming the key."""
    if cfg.graph_mode is True:  # YAML reads `graph_mode=true` as a boolean
        cfg.graph_mode = "true"
    if cfg.graph_mode != "true":
        raise ValueError(f"ICIN is given the true graph: graph_mode must be 'true', got {cfg.graph_mode!r}.")
    if cfg.train_episodes < 1:
        raise ValueError(f"train_episodes must be >= 1, got {cfg.train_episodes}.")
    for key in ("lr", "batch_size", "buffer_size", "hidden_size", "num_layers", "embed_dim", "epochs", "max_optim_steps"):
        if not cfg.icin[key] > 0:
            raise ValueError(f"icin.{key} must be > 0, got {cfg.icin[key]!r}.")
    if cfg.dagger.iteration_episodes < 1:
        raise ValueError(f"dagger.iteration_episodes must be >= 1, got {cfg.dagger.iteration_episodes}.")
    if not 0.0 <= cfg.dagger.beta_decay <= 1.0:
        raise ValueError(f"dagger.beta_decay must lie in [0, 1], got {cfg.dagger.beta_decay!r}.")
    if cfg.device != "cpu" and not torch.cuda.is_available() and not str(cfg.device).startswith("cpu"):
        raise ValueError(f"device={cfg.device!r} was asked for, but torch sees no CUDA device.")


class DaggerSchedule:
    """DAgger's mixing schedule: after iteration ``i`` the expert acts with probability
    ``beta_decay ** i`` (a trainer module, so that it is checkpointed)."""

    def __init__(self, policy: DAggerPolicy, beta_decay: float):
        self.policy, self.beta_decay, self.iteration = policy, beta_decay, 0

    def __call__(self, *_):
        self.iteration += 1
        self.policy.beta = self.beta_decay ** self.iteration

    def state_dict(self):
        return {"iteration": self.iteration}

    def load_state_dict(self, state):
        self.iteration = int(state["iteration"])
        self.policy.beta = self.beta_decay ** self.iteration


def make_policy(cfg: DictConfig, env, layout) -> ICINPolicy:
    return ICINPolicy(layout, env.action_spec, goal_dim=env.observation_spec["desired_goal"].shape[-1],
                      hidden_size=cfg.icin.hidden_size, num_layers=cfg.icin.num_layers, embed_dim=cfg.icin.embed_dim)


def train(cfg: DictConfig) -> dict:
    validate(cfg)
    set_threads(cfg)
    t_start = time.perf_counter()
    run_dir = prepare_run_dir(cfg)  # also writes config.yaml and versions.json
    seed_everything(cfg.seed)
    device = torch.device(cfg.device)

    probe = make_env(cfg, "train", None, cfg.seed)
    layout, true_graph = probe._env.unwrapped.node_layout, probe._env.unwrapped.true_graph
    nominal_graph = getattr(probe._env.unwrapped, "nominal_graph", None)
    probe.close()
    train_env = make_env(cfg, "train", true_graph, cfg.seed)
    test_env = make_env(cfg, "test", true_graph, cfg.seed + 10_000)
    max_steps = cfg.env.max_steps
    logger = make_logger(cfg, run_dir)

    learner = make_policy(cfg, train_env, layout).to(device)
    policy = DAggerPolicy(learner, ExpertPolicy(train_env), beta=1.0)
    loss_module = ImitationLoss(learner)
    optimizer = torch.optim.Adam(learner.parameters(), lr=cfg.icin.lr)
    frames_per_batch = cfg.dagger.iteration_episodes * max_steps
    total_frames = cfg.train_episodes * max_steps
    # No random initial frames: every visited state needs the expert's label, which the policy writes.
    collector = Collector(train_env, policy, frames_per_batch=frames_per_batch, total_frames=total_frames, device=device)
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(cfg.icin.buffer_size), batch_size=cfg.icin.batch_size)
    trainer = Trainer(
        collector=collector, total_frames=total_frames, frame_skip=1, optim_steps_per_batch=1,
        loss_module=loss_module, optimizer=optimizer, logger=logger, progress_bar=cfg.progress_bar,
        log_interval=0, save_trainer_interval=10**12,
    )
    rb_hook = ReplayBufferTrainer(buffer, batch_size=cfg.icin.batch_size, device=device)
    rb_hook.register(trainer)  # extend / sample, and the aggregated data set is checkpointed

    def schedule_epochs():
        # "epochs" passes over the aggregated data after each iteration, capped (the Trainer reads
        # this attribute at the start of every optimisation phase).
        steps = math.ceil(cfg.icin.epochs * len(buffer) / cfg.icin.batch_size)
        trainer.optim_steps_per_batch = max(1, min(cfg.icin.max_optim_steps, steps))

    trainer.register_op("pre_optim_steps", schedule_epochs)

    schedule = DaggerSchedule(policy, cfg.dagger.beta_decay)
    trainer.register_module("dagger_schedule", schedule)
    trainer.register_op("post_steps", schedule)

    evaluation = EvaluationHook(test_env, learner, every_episodes=cfg.eval.every_episodes,
                                num_episodes=cfg.eval.episodes, max_steps=max_steps)
    evaluation.register(trainer)

    counter = EpisodeCounter(trainer, cfg.train_episodes, lambda: {"beta": policy.beta})
    t_start -= train_with_checkpoints(cfg, run_dir, trainer, collector, counter, [train_env, test_env])

    log.info("final test: %d episodes on the test split", cfg.eval.final_episodes)
    final = evaluate_success(test_env, learner, cfg.eval.final_episodes, max_steps=max_steps,
                             progress=_progress_printer(cfg.eval.final_episodes, cfg.progress_bar))
    summary = write_outputs(cfg, run_dir, final, true_graph, true_graph, nominal_graph, evaluation.history,
                            evaluation.env_steps, time.perf_counter() - t_start,
                            extra={"dagger_iterations": schedule.iteration})
    finish_run(cfg, run_dir, logger, summary, evaluation.env_steps, [train_env, test_env])
    return summary


# Absolute, so that the recipe also runs when its main() is called from another script (a
# relative config_path is resolved against the calling module, which is not this file then).
CONFIG_DIR = str(pathlib.Path(__file__).resolve().parent / "config")


@hydra.main(version_base="1.3", config_path=CONFIG_DIR, config_name="icin")
def main(cfg: DictConfig) -> None:
    summary = train(cfg)
    print(
        f"\nICIN (DAgger, true graph) on {summary['env']} ({cfg.env.description}), seed={cfg.seed}\n"
        f"  success rate: {summary['success_rate']:.3f} over {summary['test_episodes']} test episodes\n"
        f"  {summary['env_steps']} env steps, {summary['dagger_iterations']} DAgger iterations, "
        f"{summary['wall_time_s']} s\n"
        f"  run folder: {cfg.run_dir}\n"
    )


if __name__ == "__main__":
    main()
