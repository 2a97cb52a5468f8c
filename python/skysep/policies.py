"""The fleet policies: rule-based, random and PPOA2C, as the command line flies them."""

from __future__ import annotations

import os
from typing import Mapping

import numpy as np

from . import _skysep
from ._common import rule_json


class Policy:
    """A fleet policy. Call it on a ``SkysepParallelEnv`` for actions of its live agents
    (``policy(env)``, or ``policy(env, agents)``), ``act_batch`` on a ``VectorEnv``, and, for
    PPOA2C, ``forward`` on observation arrays."""

    def __init__(self, inner: "_skysep.Policy"):
        self._inner = inner

    @property
    def name(self) -> str:
        return self._inner.name

    def reset(self, seed: int) -> None:
        """Reseeds its draws (random, and PPOA2C sampling)."""
        self._inner.reset(int(seed))

    def __call__(self, env, agents=None) -> dict[str, int]:
        agents = list(env.agents if agents is None else agents)
        ids = [env.agent_id(a) for a in agents]
        return dict(zip(agents, self._inner.act(env.episode, ids)))

    def act_batch(self, venv, fleet: str | int | None = None) -> np.ndarray:
        """Actions ``[E, N]`` for every deciding aircraft of ``venv`` (of ``fleet`` only, by
        name or index, if given); 1 (hold) elsewhere."""
        if isinstance(fleet, str):
            fleet = venv.scenario.fleets.index(fleet)
        return self._inner.act_batch(venv.episodes, fleet)

    def forward(self, ownship, intruders, mask):
        """PPOA2C: logits [B, 3] and values [B] for observation rows ``ownship`` [B, F],
        ``intruders`` [B, K, F], ``mask`` [B, K]."""
        return self._inner.forward(
            np.ascontiguousarray(ownship, dtype=np.float32),
            np.ascontiguousarray(intruders, dtype=np.float32),
            np.ascontiguousarray(mask, dtype=bool),
        )

    def __repr__(self) -> str:
        return f"skysep.Policy({self.name})"


def RuleBased(rule_params: Mapping[str, float] | None = None) -> Policy:
    """The tuned rule-based baseline (thresholds: ``desired_gap_m``, ``time_constant_s``,
    ``critical_gap_m``, ``follower_gap_m``, ``origin_guard_m``)."""
    return Policy(_skysep.Policy("rule-based", rule_params=rule_json(rule_params)))


def Random(seed: int = 0) -> Policy:
    """Uniform random actions."""
    return Policy(_skysep.Policy("random", seed=int(seed)))


def PPOA2C(weights: str | os.PathLike, greedy: bool = True, seed: int = 0) -> Policy:
    """A learned policy from a safetensors weights file (a ``skysep train`` run's
    ``weights-*.safetensors``); greedy (evaluation) or sampling."""
    return Policy(
        _skysep.Policy("ppoa2c", weights=os.fspath(weights), ppo_actions="greedy" if greedy else "sample", seed=int(seed))
    )
