"""The environments against PettingZoo's and Gymnasium's own API checks, their spaces, and
the errors bad input gets."""

from __future__ import annotations

import warnings
from pathlib import Path

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from pettingzoo.test import parallel_api_test

import skysep

LAUNCH_LOSS = "No agents present but not all possible_agents are terminated or truncated"


def test_the_parallel_env_passes_pettingzoo_parallel_api_test():
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        parallel_api_test(skysep.parallel_env(seed=0), num_cycles=1000)
    # The one warning allowed: an aircraft lost in its own launch step never decided, so it
    # was never an agent (docs/python.md#agents); random actions cause such losses.
    other = [str(w.message) for w in caught if LAUNCH_LOSS not in str(w.message)]
    assert other == []


def test_an_aircraft_missing_from_the_finished_agents_was_lost_in_its_launch_step():
    env = skysep.parallel_env(seed=1)
    rng = np.random.default_rng(0)
    missing_total = 0
    for seed in range(10):
        env.reset(seed=seed)
        finished = set()
        while env.agents:
            _, _, term, trunc, _ = env.step({a: int(rng.integers(3)) for a in env.agents})
            finished |= {a for a in term if term[a] or trunc[a]}
        status = env.state()["status"]
        assert all(s >= 2 for s in status), "every aircraft ended"
        missing = set(env.possible_agents) - finished
        missing_total += len(missing)
        for a in missing:
            assert status[env.agent_id(a)] == 3, f"{a} ended without being reported, and not by an NMAC"
        nmac_ids = {i for e in env.record()["nmac_events"] for i in e["aircraft"]}
        assert {env.agent_id(a) for a in missing} <= nmac_ids
    assert missing_total > 0, "random actions give launch losses to check"


def test_the_fleet_env_passes_gymnasium_check_env():
    env = gymnasium.make("skysep/Fleet-v0")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    # Features are normalised but unbounded (a long leg gives a large distance feature).
    other = [str(w.message) for w in caught if "infinity" not in str(w.message)]
    assert other == []


def test_observations_lie_in_their_spaces_and_the_mask_marks_the_real_intruders_first():
    env = skysep.parallel_env()
    obs, _ = env.reset(seed=4)
    seen_intruders = 0
    for _ in range(60):
        for a, o in obs.items():
            if a not in env.agents:
                continue
            assert env.observation_space(a).contains(o), a
            m = o["mask"].astype(bool)
            real = int(m.sum())
            assert m[:real].all() and not m[real:].any()
            assert not o["intruders"][real:].any(), "padding slots are zero"
            seen_intruders += real
        obs, *_ = env.step({a: 1 for a in env.agents})
    assert seen_intruders > 0


def test_the_fleet_env_steps_only_its_fleet_and_ends_when_its_aircraft_have():
    env = skysep.FleetEnv(fleet="B", others={"A": "rule-based:X"})
    obs, info = env.reset(seed=2)
    assert obs["ownship"].shape == (10, skysep.FEATURES)
    done = truncated = False
    total, steps = 0.0, 0
    while not (done or truncated):
        obs, r, done, truncated, info = env.step(np.ones(10, dtype=np.int64))
        total += r
        steps += 1
    rec = env.record()
    b = rec["fleets"][1]
    assert (b["successes"], b["nmac_losses"]) == (info["arrived"], info["nmac_losses"])
    assert b["successes"] + b["nmac_losses"] + b["truncated"] == 10
    assert truncated == (b["truncated"] > 0)
    assert abs(total - rec["fleets"][1]["reward_sum"]) < 1e-3 * max(1, rec["fleets"][1]["aircraft_steps"])
    assert steps <= rec["steps"]


def test_bad_actions_are_refused_naming_the_agent_or_the_entry():
    env = skysep.parallel_env()
    env.reset(seed=0)
    env.step({a: 1 for a in env.agents})
    agent = env.agents[0]
    before_steps, before = env.steps, env.state()
    with pytest.raises(ValueError, match=r"actions\[\d+\]: action 3 is not 0"):
        env.step({a: (3 if a == agent else 1) for a in env.agents})
    assert "B-9" not in env.agents
    with pytest.raises(ValueError, match="'B-9' is not a live agent"):
        env.step({**{a: 1 for a in env.agents}, "B-9": 1})
    with pytest.raises(ValueError, match=f"no action for '{env.agents[-1]}'"):
        env.step({a: 1 for a in env.agents[:-1]})
    # The refused calls changed nothing.
    assert env.steps == before_steps
    after = env.state()
    assert all(np.array_equal(before[k], after[k]) for k in before)
    venv = skysep.VectorEnv(2)
    with pytest.raises(ValueError, match=r"actions: shape \[3, 20\], expected \[2, 20\]"):
        venv.step(np.ones((3, 20)))


def test_bad_fleets_scenarios_and_policies_are_refused_naming_the_field(tmp_path):
    with pytest.raises(ValueError, match=r"fleets\[1\] \(B\): unknown aircraft configuration `Z`"):
        skysep.parallel_env(fleets=["X", "Z"])
    with pytest.raises(ValueError, match="fleets: 3 entries for a scenario with 2 fleets"):
        skysep.parallel_env(fleets=["X", "Y", "X"])
    with pytest.raises(ValueError, match="unknown fleet 'C'"):
        skysep.parallel_env(fleets={"C": "X"})
    with pytest.raises(ValueError, match="every fleet has a fixed policy"):
        skysep.parallel_env(fleets=["rule-based:X", "rule-based:Y"])
    bad = tmp_path / "bad.toml"
    bad.write_text("name = 3\n")
    with pytest.raises(ValueError, match="bad.toml"):
        skysep.parallel_env(scenario=bad)
    with pytest.raises(ValueError, match="cannot read"):
        skysep.PPOA2C(tmp_path / "absent.safetensors")
    (tmp_path / "junk.safetensors").write_bytes(b"\x00" * 64)
    with pytest.raises(ValueError, match="junk.safetensors"):
        skysep.PPOA2C(tmp_path / "junk.safetensors")
    with pytest.raises(ValueError, match="rule_params"):
        skysep.RuleBased({"desired_gap": 3.0})
    with pytest.raises(ValueError, match="evaluate needs a policy spec"):
        skysep.evaluate(["X", "rule-based:Y"], episodes=1)
    with pytest.raises(ValueError, match="num: 0 episodes; from 1 to 65536"):
        skysep.VectorEnv(0)
    with pytest.raises(ValueError, match="num: 70000 episodes"):
        skysep.VectorEnv(70_000)
    with pytest.raises(ValueError, match="ppo_actions: `best` is not one of greedy, sample"):
        skysep.parallel_env(ppo_actions="best")
    with pytest.raises(ValueError, match="episodes: 0"):
        skysep.evaluate(["rule-based:X", "rule-based:Y"], episodes=0)
    # A traffic mix changes the aircraft with each episode; the arrays have one size.
    mixed = Path(__file__).parents[2] / "docs/experiments/dense-grid-4x4-steady-mix-nmac5.toml"
    with pytest.raises(ValueError, match=r"traffic\.multiples: the Python bindings fly one"):
        skysep.parallel_env(scenario=mixed)


def test_a_policy_acts_only_for_aircraft_that_decide_now():
    env = skysep.parallel_env(fleets=["X", "rule-based:Y"])
    env.reset(seed=0)
    rule = skysep.RuleBased()
    acts = rule(env)
    assert set(acts) == set(env.agents) and set(acts.values()) <= {0, 1, 2}
    with pytest.raises(ValueError, match="does not decide now"):
        rule._inner.act(env.episode, [19])
