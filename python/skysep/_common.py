"""What the environments share: scenario and fleet arguments, spaces, agent names."""

from __future__ import annotations

import json
import os
from typing import Mapping, Sequence, Union

import numpy as np
from gymnasium import spaces

from . import _skysep

ScenarioLike = Union[None, str, "os.PathLike[str]", _skysep.Scenario]
FleetsLike = Union[None, Sequence[str], Mapping[str, str]]


def load_scenario(scenario: ScenarioLike) -> _skysep.Scenario:
    """None: the built-in Frisco scenario; a path: that scenario TOML file."""
    if scenario is None:
        return _skysep.Scenario.load(None)
    if isinstance(scenario, _skysep.Scenario):
        return scenario
    if isinstance(scenario, (str, os.PathLike)):
        return _skysep.Scenario.load(os.fspath(scenario))
    raise TypeError(f"scenario: expected None, a path or skysep.Scenario, got {type(scenario).__name__}")


def fleet_entries(sc: _skysep.Scenario, fleets: FleetsLike) -> list[str]:
    """One entry per scenario fleet: a configuration name (the caller decides for that
    fleet) or a policy spec ``KIND:CONFIG[@WEIGHTS]`` (that policy decides)."""
    if fleets is None:
        return list(sc.default_configs)
    if isinstance(fleets, Mapping):
        unknown = sorted(set(fleets) - set(sc.fleets))
        if unknown:
            raise ValueError(f"fleets: unknown fleet {unknown[0]!r} (scenario has: {', '.join(sc.fleets)})")
        return [str(fleets.get(name, default)) for name, default in zip(sc.fleets, sc.default_configs)]
    entries = [str(e) for e in fleets]
    if len(entries) != len(sc.fleets):
        raise ValueError(f"fleets: {len(entries)} entries for a scenario with {len(sc.fleets)} fleets ({', '.join(sc.fleets)})")
    return entries


def rule_json(rule_params: Mapping[str, float] | None) -> str | None:
    """The rule-based thresholds as the extension reads them."""
    return None if rule_params is None else json.dumps(dict(rule_params))


def agent_names(sc: _skysep.Scenario) -> list[str]:
    """``A-0``, ``A-1``, ..., ``B-0``, ...: fleet name and index within the fleet, by aircraft id."""
    names, seen = [], {}
    for f in sc.aircraft_fleets:
        fleet = sc.fleets[f]
        names.append(f"{fleet}-{seen.get(fleet, 0)}")
        seen[fleet] = seen.get(fleet, 0) + 1
    return names


def observation_space(sc: _skysep.Scenario, rows: int | None = None) -> spaces.Dict:
    """One aircraft's observation (or ``rows`` aircraft's, stacked): ownship features, intruder
    features closest first, and which intruder slots are real."""
    k, f = sc.max_intruders, sc.features
    lead = () if rows is None else (rows,)
    return spaces.Dict(
        {
            "ownship": spaces.Box(-np.inf, np.inf, shape=lead + (f,), dtype=np.float32),
            "intruders": spaces.Box(-np.inf, np.inf, shape=lead + (k, f), dtype=np.float32),
            "mask": spaces.MultiBinary(list(lead + (k,))),
        }
    )


def as_int8(mask: np.ndarray) -> np.ndarray:
    """A bool mask as the int8 array MultiBinary holds (a view, no copy)."""
    return mask.view(np.int8)
