"""Goal-conditioned SAC (Haarnoja et al. 2018), the paper's model-free baseline, from TorchRL parts.

    python recipes/sac.py                                   # Chemistry, 5 objects, chain, setting I
    python recipes/sac.py env=stack env.setting=S seed=1    # the paper's Stack hyper-parameters
    python recipes/sac.py env=crash                         # continuous actions (TanhNormal actor)
    python recipes/sac.py --multirun env=unlock seed=0,1,2  # several seeds

Actor and critics read ``concat(observation, desired_goal)``. The loss is TorchRL's own:

* categorical actions (Chemistry, Unlock): :class:`~torchrl.objectives.DiscreteSACLoss` with a
  ``OneHotCategorical`` actor and a critic that outputs one Q-value per action;
* Stack's ``MultiOneHot([5, 5, 2])`` action: the same, over the 50 joint combinations
  (:class:`~torchrl_grader.envs.transforms.JointCategoricalAction`). A factorised policy would need
  a factorised critic (``Q = Q_colour + Q_shape + Q_stop``), which cannot express that the colour
  and shape are worth something only together (the next goal object) and only when not stopping;
  50 joint values are few enough to score each one;
* a ``Bounded`` action (Crash): :class:`~torchrl.objectives.SACLoss` with a ``TanhNormal`` actor
  and a state-action critic.

Loop (one TorchRL ``Trainer`` iteration per collected batch of ``env.max_steps`` frames, about one
episode, as ``recipes/grader.py``): collect with the stochastic actor (uniform actions for the
first ``collector.init_random_frames`` frames), add to the replay buffer, take
``sac.update_iterations`` gradient steps per collected frame, each followed by a soft update of the
target critics; every ``eval.every_episodes`` episodes, test the actor on the test split (its mean
or mode; ``eval.exploration=random``: its samples);
stop after ``train_episodes`` finished episodes. The run folder holds ``summary.json``,
``curves.csv`` / ``curves.png``, the CSV logs and the W&B (offline) files.
"""
from __future__ import annotations

import logging
import pathlib
import sys
import time

import hydra
import torch
from omegaconf import DictConfig
from tensordict.nn import NormalParamExtractor, TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import Bounded, LazyTensorStorage, MultiOneHot, OneHot, TensorDictReplayBuffer
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import ExplorationType
from torchrl.modules import MLP, OneHotCategorical, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import DiscreteSACLoss, LossModule, SACLoss, SoftUpdate
from torchrl.trainers import ReplayBufferTrainer, Trainer

# Recipes are scripts, not a package: share grader.py's env, logging and output helpers.
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from grader import (  # noqa: E402
    EpisodeCounter, _progress_printer, finish_run, make_env, make_logger, prepare_run_dir, seed_everything,
    set_threads, train_with_checkpoints, write_outputs,
)

from torchrl_grader.envs.transforms import JointCategoricalAction  # noqa: E402
from torchrl_grader.trainers import EvaluationHook, evaluate_success  # noqa: E402

log = logging.getLogger("sac")

GOAL_KEYS = ["observation", "desired_goal"]


def validate(cfg: DictConfig) -> None:
    """Start-up checks with messages naming the key."""
    if cfg.train_episodes < 1:
        raise ValueError(f"train_episodes must be >= 1, got {cfg.train_episodes}.")
    for key in ("lr", "tau", "batch_size", "buffer_size", "hidden_size", "num_layers", "update_iterations"):
        if not cfg.sac[key] > 0:
            raise ValueError(f"sac.{key} must be > 0, got {cfg.sac[key]!r}.")
    if not 0.0 < cfg.sac.tau <= 1.0:
        raise ValueError(f"sac.tau must lie in (0, 1], got {cfg.sac.tau!r}.")
    if cfg.device != "cpu" and not torch.cuda.is_available() and not str(cfg.device).startswith("cpu"):
        raise ValueError(f"device={cfg.device!r} was asked for, but torch sees no CUDA device.")
    eval_exploration(cfg)


EVAL_EXPLORATION = {"deterministic": ExplorationType.DETERMINISTIC, "random": ExplorationType.RANDOM}


def eval_exploration(cfg: DictConfig) -> ExplorationType:
    """The actor's exploration type in the tests, from ``eval.exploration``."""
    name = cfg.eval.get("exploration", "deterministic")
    if name not in EVAL_EXPLORATION:
        raise ValueError(f"eval.exploration must be one of {sorted(EVAL_EXPLORATION)}, got {name!r}.")
    return EVAL_EXPLORATION[name]


def make_sac_env(cfg: DictConfig, split: str, seed: int):
    """The env of ``cfg.env``; a multi-categorical action becomes one joint categorical."""
    env = make_env(cfg, split, None, seed)
    if isinstance(env.action_spec, MultiOneHot):
        env = TransformedEnv(env, JointCategoricalAction())
    return env


def make_sac_loss(cfg: DictConfig, env) -> tuple[ProbabilisticActor, LossModule]:
    """Actor and TorchRL SAC loss for ``env``'s action spec (see the module docstring)."""
    obs_dim = env.observation_spec["observation"].shape[-1]
    goal_dim = env.observation_spec["desired_goal"].shape[-1]
    spec = env.action_spec
    cells = [cfg.sac.hidden_size] * cfg.sac.num_layers

    def mlp(in_features: int, out_features: int) -> MLP:
        return MLP(in_features=in_features, out_features=out_features, num_cells=cells, activation_class=nn.ReLU)

    if isinstance(spec, OneHot):
        n = spec.space.n
        actor = ProbabilisticActor(
            TensorDictModule(mlp(obs_dim + goal_dim, n), in_keys=GOAL_KEYS, out_keys=["logits"]),
            in_keys=["logits"], spec=spec, distribution_class=OneHotCategorical,
        )
        qvalue = TensorDictModule(mlp(obs_dim + goal_dim, n), in_keys=GOAL_KEYS, out_keys=["action_value"])
        loss = DiscreteSACLoss(actor, qvalue, action_space=spec, num_actions=n, alpha_init=cfg.sac.alpha,
                               fixed_alpha=cfg.sac.fixed_alpha, target_entropy_weight=cfg.sac.target_entropy_weight)
    elif isinstance(spec, Bounded):
        d = spec.shape[-1]
        actor = ProbabilisticActor(
            TensorDictSequential(
                TensorDictModule(mlp(obs_dim + goal_dim, 2 * d), in_keys=GOAL_KEYS, out_keys=["params"]),
                TensorDictModule(NormalParamExtractor(), in_keys=["params"], out_keys=["loc", "scale"]),
            ),
            in_keys=["loc", "scale"], spec=spec, distribution_class=TanhNormal,
            distribution_kwargs={"low": spec.space.low, "high": spec.space.high},
        )
        qvalue = ValueOperator(mlp(obs_dim + goal_dim + d, 1), in_keys=[*GOAL_KEYS, "action"])
        loss = SACLoss(actor, qvalue, num_qvalue_nets=2, alpha_init=cfg.sac.alpha, fixed_alpha=cfg.sac.fixed_alpha)
    else:
        raise TypeError(
            f"SAC here supports OneHot, MultiOneHot (as a joint OneHot) and Bounded action specs, got {type(spec).__name__}."
        )
    loss.make_value_estimator(gamma=cfg.sac.gamma)
    return actor, loss


def train(cfg: DictConfig) -> dict:
    validate(cfg)
    set_threads(cfg)
    t_start = time.perf_counter()
    run_dir = prepare_run_dir(cfg)  # also writes config.yaml and versions.json
    seed_everything(cfg.seed)
    device = torch.device(cfg.device)

    train_env = make_sac_env(cfg, "train", cfg.seed)
    test_env = make_sac_env(cfg, "test", cfg.seed + 10_000)
    max_steps = cfg.env.max_steps
    logger = make_logger(cfg, run_dir)
    actor, loss_module = make_sac_loss(cfg, train_env)
    loss_module.to(device)

    total_frames = cfg.train_episodes * max_steps
    collector = Collector(
        train_env, actor, frames_per_batch=cfg.collector.frames_per_batch, total_frames=total_frames,
        init_random_frames=cfg.collector.init_random_frames, device=device,
    )
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(cfg.sac.buffer_size), batch_size=cfg.sac.batch_size)
    # One optimizer over actor and critics is exact: TorchRL's SAC losses detach the critic in the
    # actor loss and the actor in the critic target, so the summed loss gives each its own gradient.
    optimizer = torch.optim.Adam(loss_module.parameters(), lr=cfg.sac.lr)
    trainer = Trainer(
        collector=collector, total_frames=total_frames, frame_skip=1,
        optim_steps_per_batch=cfg.sac.update_iterations * cfg.collector.frames_per_batch,
        loss_module=loss_module, optimizer=optimizer, logger=logger, progress_bar=cfg.progress_bar,
        log_interval=0, save_trainer_interval=10**12,
    )
    rb_hook = ReplayBufferTrainer(buffer, batch_size=cfg.sac.batch_size, device=device)
    target_update = SoftUpdate(loss_module, tau=cfg.sac.tau)
    trainer.register_op("post_optim", target_update.step)

    exploration = eval_exploration(cfg)
    evaluation = EvaluationHook(test_env, actor, every_episodes=cfg.eval.every_episodes,
                                num_episodes=cfg.eval.episodes, max_steps=max_steps, exploration_type=exploration)
    evaluation.register(trainer)

    rb_hook.register(trainer)  # the replay buffer is part of the trainer's (checkpointed) state
    counter = EpisodeCounter(trainer, cfg.train_episodes)
    t_start -= train_with_checkpoints(cfg, run_dir, trainer, collector, counter, [train_env, test_env])

    log.info("final test: %d episodes on the test split", cfg.eval.final_episodes)
    final = evaluate_success(test_env, actor, cfg.eval.final_episodes, max_steps=max_steps,
                             progress=_progress_printer(cfg.eval.final_episodes, cfg.progress_bar),
                             exploration_type=exploration)
    summary = write_outputs(cfg, run_dir, final, None, None, None, evaluation.history, evaluation.env_steps,
                            time.perf_counter() - t_start)
    finish_run(cfg, run_dir, logger, summary, evaluation.env_steps, [train_env, test_env])
    return summary


# Absolute, so that the recipe also runs when its main() is called from another script (a
# relative config_path is resolved against the calling module, which is not this file then).
CONFIG_DIR = str(pathlib.Path(__file__).resolve().parent / "config")


@hydra.main(version_base="1.3", config_path=CONFIG_DIR, config_name="sac")
def main(cfg: DictConfig) -> None:
    summary = train(cfg)
    print(
        f"\nSAC on {summary['env']} ({cfg.env.description}), seed={cfg.seed}\n"
        f"  success rate: {summary['success_rate']:.3f} over {summary['test_episodes']} test episodes\n"
        f"  {summary['env_steps']} env steps, {summary['wall_time_s']} s\n"
        f"  run folder: {cfg.run_dir}\n"
    )


if __name__ == "__main__":
    main()
