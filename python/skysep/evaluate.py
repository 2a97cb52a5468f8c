"""The paper's Table I column, as ``skysep eval`` computes it."""

from __future__ import annotations

import json
from typing import Mapping, Sequence

from ._common import ScenarioLike, fleet_entries, load_scenario, rule_json
from . import _skysep


def evaluate(
    fleets: Sequence[str] | Mapping[str, str],
    episodes: int = 100,
    seed: int = 0,
    scenario: ScenarioLike = None,
    threads: int | None = None,
    ppo_actions: str = "greedy",
    rule_params: Mapping[str, float] | None = None,
) -> dict:
    """Runs ``episodes`` evaluation episodes with one policy spec per company
    (``"ppoa2c:X@a.safetensors"``, ``"rule-based:Y"``, ``"random:Y"``) and returns what
    ``skysep eval --seed SEED --episodes EPISODES`` writes to summary.json: ``summary`` (NMACs,
    N_s, mission times, F_t, rewards, per fleet), ``policies``, ``seed``, ..., plus ``table``
    (the Table I rows as ``[metric, value]`` pairs, summary.csv's). The result does not depend
    on ``threads`` (default: all cores)."""
    sc = load_scenario(scenario)
    entries = fleet_entries(sc, fleets)
    return json.loads(
        _skysep.evaluate_json(entries, int(episodes), int(seed), sc, threads, ppo_actions, rule_json(rule_params))
    )
