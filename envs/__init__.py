"""The paper's environments as Gymnasium goal envs, installed as ``grader_envs``.

Importing the package registers them under the ``grader/`` namespace::

    import gymnasium as gym
    import grader_envs  # noqa: F401
    env = gym.make("grader/Chemistry-v0", num_objects=10, graph="collider", setting="I", split="test")

Every env exposes ``env.unwrapped.node_layout`` (a :class:`torchrl_grader.NodeLayout`) and
``env.unwrapped.true_graph`` (a :class:`torchrl_grader.CausalGraph` derived from the env's code).
"""
from __future__ import annotations

from gymnasium.envs.registration import register, registry

from .chemistry import GRAPHS as CHEMISTRY_GRAPHS
from .chemistry import ChemistryEnv
from .stack import StackEnv
from .unlock import UnlockEnv

__all__ = ["ChemistryEnv", "CHEMISTRY_GRAPHS", "CrashEnv", "StackEnv", "UnlockEnv", "make_chemistry", "registered_ids"]


def _register(env_id: str, entry_point: str, **kwargs) -> None:
    if env_id not in registry:
        register(id=env_id, entry_point=entry_point, kwargs=kwargs)


_register("grader/Chemistry-v0", "grader_envs.chemistry:ChemistryEnv")
for _setting in ("I", "S"):
    for _split in ("train", "test"):
        _register(f"grader/Chemistry-{_setting}-{_split}-v0", "grader_envs.chemistry:ChemistryEnv", setting=_setting, split=_split)
# Stack: the generic id takes setting/split as keyword arguments; one id per setting and split too.
_register("grader/Stack-v0", "grader_envs.stack:StackEnv")
for _setting in ("I", "S", "C"):
    for _split in ("train", "test"):
        _register(f"grader/Stack-{_setting}-{_split}-v0", "grader_envs.stack:StackEnv", setting=_setting, split=_split)
_register("grader/Unlock-v0", "grader_envs.unlock:UnlockEnv")
for _setting in ("I", "S", "C"):
    for _split in ("train", "test"):
        _register(f"grader/Unlock-{_setting}-{_split}-v0", "grader_envs.unlock:UnlockEnv", setting=_setting, split=_split)

# Crash: imported lazily (highway-env takes about a second to import), see __getattr__ below.
_register("grader/Crash-v0", "grader_envs.crash:CrashEnv")
for _setting in ("I", "S", "C"):
    for _split in ("train", "test"):
        _register(f"grader/Crash-{_setting}-{_split}-v0", "grader_envs.crash:CrashEnv", setting=_setting, split=_split)


def __getattr__(name: str):
    if name == "CrashEnv":
        from .crash import CrashEnv

        return CrashEnv
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def registered_ids() -> list[str]:
    """Every ``grader/`` env id."""
    return sorted(k for k in registry if k.startswith("grader/"))


def make_chemistry(**kwargs) -> ChemistryEnv:
    """``ChemistryEnv(**kwargs)``; see its docstring for the arguments."""
    return ChemistryEnv(**kwargs)
