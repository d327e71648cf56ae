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

__all__ = ["ChemistryEnv", "CHEMISTRY_GRAPHS", "make_chemistry"]

if "grader/Chemistry-v0" not in registry:
    register(id="grader/Chemistry-v0", entry_point="grader_envs.chemistry:ChemistryEnv")


def make_chemistry(**kwargs) -> ChemistryEnv:
    """``ChemistryEnv(**kwargs)``; see its docstring for the arguments."""
    return ChemistryEnv(**kwargs)
