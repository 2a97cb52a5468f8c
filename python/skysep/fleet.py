"""The Gymnasium ``Env`` of one company: its fleet is the agent, one slot per aircraft."""

from __future__ import annotations

import json
from typing import Mapping

import gymnasium
import numpy as np
from gymnasium import spaces

from . import _skysep
from ._common import ScenarioLike, as_int8, load_scenario, observation_space, rule_json


class FleetEnv(gymnasium.Env):
    """One company learns; the others fly given policies.

    The agent is the company's fleet with one slot per aircraft (in launch order along each
    route, ``A-0`` ... in ``SkysepParallelEnv``'s names). Observation: ``ownship`` [M, F],
    ``intruders`` [M, K, F], ``mask`` [M, K] and ``active`` [M] (1 for the slots whose aircraft
    is flying and decides; the rest are zeros). Action: ``MultiDiscrete([3] * M)`` (entries of
    inactive slots are not read). Reward: the sum over the fleet's aircraft of the paper's
    per-aircraft reward. The episode ends when all of the company's aircraft have ended
    (truncated if one was still flying at the horizon, else terminated); the other companies
    fly on inside the simulator as they would in the full episode.

    ``others``: policy spec per other company by name (default ``rule-based`` on its own
    configuration), e.g. ``{"B": "ppoa2c:Y@b.safetensors"}``. ``config``: the company's
    aircraft configuration (default its own).
    """

    metadata = {"render_modes": []}

    def __init__(
        self,
        fleet: str = "A",
        scenario: ScenarioLike = None,
        config: str | None = None,
        others: Mapping[str, str] | None = None,
        rule_params: Mapping[str, float] | None = None,
        ppo_actions: str = "greedy",
    ):
        self.scenario = load_scenario(scenario)
        sc = self.scenario
        if fleet not in sc.fleets:
            raise ValueError(f"fleet: unknown fleet {fleet!r} (scenario has: {', '.join(sc.fleets)})")
        others = dict(others or {})
        if fleet in others:
            raise ValueError(f"others: {fleet!r} is the learning fleet")
        unknown = sorted(set(others) - set(sc.fleets))
        if unknown:
            raise ValueError(f"others: unknown fleet {unknown[0]!r} (scenario has: {', '.join(sc.fleets)})")
        me = sc.fleets.index(fleet)
        entries = []
        for f, (name, default) in enumerate(zip(sc.fleets, sc.default_configs)):
            if f == me:
                entries.append(config or default)
            else:
                entries.append(others.get(name, f"rule-based:{default}"))
        self.fleet = fleet
        self.fleet_entries = entries
        self._episode = _skysep.Episode(sc, entries, rule_json(rule_params), ppo_actions)
        self._slots = np.array([i for i, f in enumerate(sc.aircraft_fleets) if f == me], dtype=np.intp)
        m = len(self._slots)
        space = observation_space(sc, rows=m)
        space.spaces["active"] = spaces.MultiBinary(m)
        self.observation_space = space
        self.action_space = spaces.MultiDiscrete([3] * m)
        self._actions = np.ones(len(sc.aircraft_fleets), dtype=np.int64)
        self._arrays = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """``seed``: the episode seed itself (as ``SkysepParallelEnv.reset``); without one,
        the next draw of the generator ``seed`` last started."""
        super().reset(seed=seed)
        episode_seed = int(seed) if seed is not None else int(self.np_random.integers(0, 2**63))
        self._arrays = self._episode.reset(episode_seed)
        return self._obs(), {"seed": episode_seed}

    def step(self, action):
        if self._arrays is None:
            raise RuntimeError("step before reset")
        action = np.asarray(action)
        if action.shape != self._slots.shape:
            raise ValueError(f"action: shape {action.shape}, expected {self._slots.shape} (one per aircraft of fleet {self.fleet})")
        self._actions[self._slots] = action
        self._arrays = arrays = self._episode.step(self._actions)
        reward = float(arrays["reward"][self._slots].sum())
        status = self._episode.state()["status"][self._slots]
        done = bool(np.all(status >= 2))
        truncated = done and bool(np.any(status == 4))
        info = {"arrived": int(np.sum(status == 2)), "nmac_losses": int(np.sum(status == 3))}
        if arrays["terminated"].any() or arrays["truncated"].any():
            info["nmacs"] = json.loads(self._episode.nmacs_json())
        return self._obs(), reward, done and not truncated, truncated, info

    def record(self) -> dict:
        """The episode's record so far (``skysep eval``'s per-episode record)."""
        return json.loads(self._episode.record_json())

    def _obs(self):
        a, s = self._arrays, self._slots
        return {
            "ownship": a["ownship"][s],
            "intruders": a["intruders"][s],
            "mask": as_int8(a["mask"][s]),
            "active": a["decides"][s].astype(np.int8),
        }


if "skysep/Fleet-v0" not in gymnasium.registry:
    gymnasium.register(id="skysep/Fleet-v0", entry_point="skysep.fleet:FleetEnv")
