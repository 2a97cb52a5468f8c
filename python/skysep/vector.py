"""Many episodes stepped in one call: numpy in, numpy out, no per-agent Python loop."""

from __future__ import annotations

import json
from typing import Mapping

import numpy as np

from . import _skysep
from ._common import FleetsLike, ScenarioLike, agent_names, fleet_entries, load_scenario, rule_json


class VectorEnv:
    """``num_envs`` episodes of the shared airspace, advanced together.

    Every array is indexed ``[episode, aircraft id]`` (aircraft ids as in ``agent_names``):
    ``step(actions)`` takes int64 actions ``[E, N]`` (read only where ``decides`` is true) and
    returns a dict of ``ownship`` [E, N, F], ``intruders`` [E, N, K, F], ``mask`` [E, N, K],
    ``decides``, ``reward``, ``terminated``, ``truncated`` [E, N] and ``episode_done`` [E].
    An episode that ends starts the next one in the same call (its first observations are
    returned); episode ``e`` of base seed ``seed`` is ``skysep eval --seed seed``'s episode
    ``e``, and ``finished()`` gives the records of the ended ones. Fleets as ``parallel_env``.
    """

    def __init__(
        self,
        num_envs: int,
        scenario: ScenarioLike = None,
        fleets: FleetsLike = None,
        seed: int = 0,
        rule_params: Mapping[str, float] | None = None,
        ppo_actions: str = "greedy",
    ):
        self.scenario = load_scenario(scenario)
        self.fleet_entries = fleet_entries(self.scenario, fleets)
        self._args = (self.fleet_entries, rule_json(rule_params), ppo_actions)
        self.num_envs = int(num_envs)
        self.agent_names = agent_names(self.scenario)
        self.num_aircraft = len(self.agent_names)
        #: Fleet index of each aircraft id.
        self.aircraft_fleets = np.asarray(self.scenario.aircraft_fleets, dtype=np.intp)
        self._episodes = self._make(seed)

    def _make(self, seed: int) -> "_skysep.Episodes":
        entries, rules, mode = self._args
        return _skysep.Episodes(self.scenario, self.num_envs, int(seed), entries, rules, mode)

    def reset(self, seed: int | None = None) -> dict[str, np.ndarray]:
        """Starts over at episode 0 of base seed ``seed`` (or of the current base seed)."""
        if seed is not None:
            self._episodes = self._make(seed)
        return self._episodes.observe()

    def step(self, actions: np.ndarray) -> dict[str, np.ndarray]:
        return self._episodes.step(np.ascontiguousarray(actions, dtype=np.int64))

    def finished(self) -> list[dict]:
        """Records of the episodes that ended since the last call, in the order they ended."""
        return json.loads(self._episodes.take_finished_json())

    @property
    def episodes(self) -> "_skysep.Episodes":
        """The underlying extension batch (what ``Policy.act_batch`` acts on)."""
        return self._episodes
