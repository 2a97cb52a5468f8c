"""The PettingZoo ``ParallelEnv``: every aircraft of the caller's fleets is an agent."""

from __future__ import annotations

import functools
import json
from typing import Any, Mapping

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from . import _skysep
from ._common import (
    FleetsLike,
    ScenarioLike,
    agent_names,
    as_int8,
    fleet_entries,
    load_scenario,
    observation_space,
    rule_json,
)

#: Action indices: what the network's logits and every ``step`` use.
ACTION_NAMES = ("decelerate", "hold", "accelerate")

_OUTCOMES = {2: "success", 3: "nmac", 4: "truncated"}


class SkysepParallelEnv(ParallelEnv):
    """The shared airspace as a PettingZoo ``ParallelEnv``.

    Agents are the aircraft of the fleets given as configuration names (``"X"``), named
    ``<fleet>-<index>`` (``A-0`` ... ``B-9`` in Frisco); fleets given as policy specs
    (``"rule-based:Y"``, ``"ppoa2c:X@weights.safetensors"``) fly that policy inside the
    simulator. An agent appears when its aircraft launches and leaves when it arrives
    (terminated), is lost in an NMAC (terminated) or is still flying at the horizon
    (truncated). Steps where none of the agents is flying are taken at once.

    Observation (``observation_space``): ``ownship`` [F], ``intruders`` [K, F] closest first,
    ``mask`` [K] (1 for real intruder slots, which come first); F = 4 normalised features
    (distance to the next waypoint or to the ownship, speed, heading, acceleration), K =
    aircraft - 1. Actions: 0 decelerate, 1 hold, 2 accelerate. Rewards: the paper's per-step
    reward summed over the step(s). Infos: ``fleet``, ``outcome`` when the flight ended, and
    ``nmac`` (True in the step it was lost).
    """

    metadata = {"name": "skysep_v0", "render_modes": [], "is_parallelizable": True}

    def __init__(
        self,
        scenario: ScenarioLike = None,
        fleets: FleetsLike = None,
        seed: int | None = None,
        rule_params: Mapping[str, float] | None = None,
        ppo_actions: str = "greedy",
    ):
        self.scenario = load_scenario(scenario)
        self.fleet_entries = fleet_entries(self.scenario, fleets)
        self._episode = _skysep.Episode(self.scenario, self.fleet_entries, rule_json(rule_params), ppo_actions)
        names = agent_names(self.scenario)
        fleet_of = self.scenario.aircraft_fleets
        controlled = [":" not in self.fleet_entries[f] for f in fleet_of]
        self._names = names
        self._fleet_names = [self.scenario.fleets[f] for f in fleet_of]
        self._ids = {n: i for i, n in enumerate(names) if controlled[i]}
        self.possible_agents = [n for i, n in enumerate(names) if controlled[i]]
        if not self.possible_agents:
            raise ValueError("fleets: every fleet has a fixed policy; give at least one a configuration name to control it")
        self._obs_space = observation_space(self.scenario)
        self._act_space = spaces.Discrete(3)
        self.agents: list[str] = []
        self._rng = np.random.default_rng(seed)
        self._actions = np.ones(len(names), dtype=np.int64)
        self._last: dict[str, np.ndarray] | None = None
        self.last_seed: int | None = None
        self._resets = 0

    @functools.lru_cache(maxsize=None)
    def observation_space(self, agent: str) -> spaces.Dict:
        return self._obs_space

    @functools.lru_cache(maxsize=None)
    def action_space(self, agent: str) -> spaces.Discrete:
        return self._act_space

    def reset(self, seed: int | None = None, options: dict | None = None):
        """Starts an episode. ``seed`` is the episode seed itself (the one ``skysep replay
        --seed`` and the ``seed`` of ``skysep eval``'s episode records take); without one, the
        next seed of the generator the constructor's ``seed`` started. ``options["episode"]``
        sets the episode's index in its record (default: how many resets came before)."""
        if seed is not None:
            self._rng = np.random.default_rng(seed)
            episode_seed = int(seed)
        else:
            episode_seed = int(self._rng.integers(0, 2**63))
        if not 0 <= episode_seed < 2**64:
            raise ValueError(f"seed: {episode_seed} is not in [0, 2^64)")
        self.last_seed = episode_seed
        index = int((options or {}).get("episode", self._resets))
        if index < 0:
            raise ValueError(f"options['episode']: {index} is negative")
        self._resets += 1
        arrays = self._episode.reset(episode_seed, index)
        self._last = arrays
        self.agents = self._deciding(arrays)
        obs = {a: self._observation(arrays, self._ids[a]) for a in self.agents}
        infos = {a: {"fleet": self._fleet_names[self._ids[a]]} for a in self.agents}
        return obs, infos

    def step(self, actions: Mapping[str, Any]):
        if self._last is None:
            raise RuntimeError("step before reset")
        live = set(self.agents)
        for agent, action in actions.items():
            if agent not in live:
                raise ValueError(f"actions: {agent!r} is not a live agent now")
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise ValueError(f"actions: no action for {missing[0]!r} (every live agent needs one)")
        vec = self._actions
        vec.fill(1)
        for agent, action in actions.items():
            vec[self._ids[agent]] = int(action)
        arrays = self._episode.step(vec)
        self._last = arrays
        before = self.agents
        after = self._deciding(arrays)
        keys = before + [a for a in after if a not in live]
        reward, term, trunc = arrays["reward"], arrays["terminated"], arrays["truncated"]
        nmacs = {i for e in json.loads(self._episode.nmacs_json()) for i in e["aircraft"]} if term.any() else set()
        obs, rewards, terminations, truncations, infos = {}, {}, {}, {}, {}
        for a in keys:
            i = self._ids[a]
            obs[a] = self._observation(arrays, i)
            rewards[a] = float(reward[i])
            terminations[a] = bool(term[i])
            truncations[a] = bool(trunc[i])
            info = {"fleet": self._fleet_names[i]}
            if term[i] or trunc[i]:
                info["outcome"] = "truncated" if trunc[i] else ("nmac" if i in nmacs else "success")
                info["nmac"] = i in nmacs
            infos[a] = info
        self.agents = after
        return obs, rewards, terminations, truncations, infos

    def state(self) -> dict[str, np.ndarray]:
        """Every aircraft's x, y (metres), v (m/s), s (metres along its route), status (0
        waiting, 1 flying, 2 arrived, 3 NMAC, 4 truncated) and last action, by aircraft id."""
        return self._episode.state()

    def record(self) -> dict:
        """The episode's record (what ``skysep eval`` writes per episode to episodes.json)."""
        return json.loads(self._episode.record_json())

    def nmacs(self) -> list[dict]:
        """The NMACs of the last step."""
        return json.loads(self._episode.nmacs_json())

    @property
    def steps(self) -> int:
        """Decision steps taken so far in the episode."""
        return self._episode.steps

    def agent_id(self, agent: str) -> int:
        """The aircraft id of ``agent`` (its index in ``state()``)."""
        return self._ids[agent]

    def _deciding(self, arrays) -> list[str]:
        return [self._names[i] for i in np.flatnonzero(arrays["decides"])]

    @staticmethod
    def _observation(arrays, i: int) -> dict[str, np.ndarray]:
        return {
            "ownship": arrays["ownship"][i],
            "intruders": arrays["intruders"][i],
            "mask": as_int8(arrays["mask"][i]),
        }

    @property
    def episode(self) -> "_skysep.Episode":
        """The underlying extension episode (what the policies act on)."""
        return self._episode

    def close(self):
        pass


def parallel_env(
    scenario: ScenarioLike = None,
    fleets: FleetsLike = None,
    seed: int | None = None,
    **kwargs,
) -> SkysepParallelEnv:
    """The shared airspace as a PettingZoo ``ParallelEnv`` (see ``SkysepParallelEnv``).

    ``scenario``: None (the built-in Frisco layout) or a scenario TOML file. ``fleets``: one
    entry per company, as a list in scenario order or a dict by fleet name: a configuration
    name (``"X"``: your agents) or a policy spec (``"rule-based:Y"``: flown by that policy).
    Default: every company's own configuration, all yours."""
    return SkysepParallelEnv(scenario=scenario, fleets=fleets, seed=seed, **kwargs)
