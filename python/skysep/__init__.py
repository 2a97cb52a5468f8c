"""skysep from Python: the shared-airspace simulator of several companies' drone fleets as
PettingZoo and Gymnasium environments, its fleet policies, and the paper's Table I evaluation.

The simulator is skysep's own Rust code (the ``skysep._skysep`` extension), the same code the
``skysep`` command line trains and evaluates with: a seed gives the same episode here as there,
value for value. docs/python.md in the repository is the guide.

    import skysep
    env = skysep.parallel_env(seed=0)              # PettingZoo ParallelEnv, agents = aircraft
    env = skysep.FleetEnv(fleet="A")               # Gymnasium Env: one company learns
    venv = skysep.VectorEnv(num_envs=64, seed=0)   # many episodes per call, numpy in and out
    skysep.evaluate(["rule-based:X", "rule-based:Y"], episodes=100)  # a Table I column
"""

from ._skysep import ACTIONS, FEATURES, Scenario, __version__
from .env import ACTION_NAMES, SkysepParallelEnv, parallel_env
from .evaluate import evaluate
from .fleet import FleetEnv
from .policies import PPOA2C, Policy, Random, RuleBased
from .vector import VectorEnv

__all__ = [
    "ACTIONS",
    "ACTION_NAMES",
    "FEATURES",
    "FleetEnv",
    "PPOA2C",
    "Policy",
    "Random",
    "RuleBased",
    "Scenario",
    "SkysepParallelEnv",
    "VectorEnv",
    "__version__",
    "evaluate",
    "parallel_env",
]
