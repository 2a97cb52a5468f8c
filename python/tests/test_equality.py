"""Python gives what the Rust command line gives, value for value: a seeded episode step by
step (against ``skysep replay``'s track), episodes driven from observation arrays and from
the vectorised env (against ``skysep eval``'s records), and the Table I column (against
``skysep eval``'s summary)."""

from __future__ import annotations

import csv

import numpy as np

import skysep

from conftest import STEADY, read_json


def test_a_seeded_episode_is_the_rust_episode_value_for_value(cli):
    # Fleet A decided from Python by the rule, fleet B random inside the simulator: NMACs,
    # launches, arrivals and steps without an A aircraft flying all happen.
    ev = cli("eval", "--a", "rule-based:X", "--b", "random:Y", "--episodes", "3", "--seed", "5")
    records = read_json(ev / "episodes.json")
    assert sum(r["nmac_total"] for r in records) > 0
    env = skysep.parallel_env(fleets=["X", "random:Y"])
    rule = skysep.RuleBased()
    for want in records:
        track = read_json(cli("replay", "--seed", str(want["seed"]), "--a", "rule-based:X", "--b", "random:Y", "--no-gif") / "track.json")
        frames = {f["step"]: f for f in track["frames"]}
        env.reset(seed=want["seed"], options={"episode": want["episode"]})
        compared = 0
        while True:
            frame = frames[env.steps]
            state = env.state()
            flying = [p["id"] for p in frame["aircraft"]]
            assert flying == list(np.flatnonzero(state["status"] == 1)), f"step {env.steps}"
            for p in frame["aircraft"]:
                i = p["id"]
                assert (state["x"][i], state["y"][i], state["v"][i]) == (p["x"], p["y"], p["v"]), f"step {env.steps} aircraft {i}"
            if not env.agents:
                break
            actions = rule(env)
            by_id = {p["id"]: p["action"] for p in frame["aircraft"]}
            for a, act in actions.items():
                assert skysep.ACTION_NAMES[act] == by_id[env.agent_id(a)], f"step {env.steps} {a}"
            env.step(actions)
            compared += 1
        assert compared > 100
        assert env.record() == want


def test_ppoa2c_decisions_from_the_observation_arrays_fly_the_episodes_skysep_eval_flies(cli, weights):
    wa, _ = weights
    ev = cli("eval", "--scenario", str(STEADY), "--a", f"ppoa2c:X@{wa}", "--b", "rule-based:Y", "--episodes", "3", "--seed", "1")
    records = read_json(ev / "episodes.json")
    policy = skysep.PPOA2C(wa)
    env = skysep.parallel_env(scenario=STEADY, fleets=["X", "rule-based:Y"])
    decisions = 0
    for want in records:
        obs, _ = env.reset(seed=want["seed"], options={"episode": want["episode"]})
        while env.agents:
            agents = list(env.agents)
            own = np.stack([obs[a]["ownship"] for a in agents])
            intr = np.stack([obs[a]["intruders"] for a in agents])
            mask = np.stack([obs[a]["mask"] for a in agents]).astype(bool)
            logits, values = policy.forward(own, intr, mask)
            assert logits.shape == (len(agents), 3) and values.shape == (len(agents),)
            greedy = logits.argmax(axis=1)
            assert list(greedy) == list(policy(env, agents).values()), "arrays and simulator agree"
            obs, *_ = env.step(dict(zip(agents, greedy.tolist())))
            decisions += len(agents)
        assert env.record() == want
    assert decisions > 1000


def test_the_vector_env_runs_skysep_evals_episodes_in_order(cli):
    ev = cli("eval", "--a", "rule-based:X", "--b", "random:Y", "--episodes", "10", "--seed", "2")
    want = read_json(ev / "episodes.json")
    venv = skysep.VectorEnv(4, fleets=["X", "random:Y"], seed=2)
    rule = skysep.RuleBased()
    obs = venv.reset()
    got = []
    while not {r["episode"] for r in want} <= {r["episode"] for r in got}:
        actions = rule.act_batch(venv, fleet="A")
        assert set(np.unique(actions[obs["decides"]])) <= {0, 1, 2}
        obs = venv.step(actions)
        got += venv.finished()
    got = sorted(got, key=lambda r: r["episode"])[: len(want)]
    assert got == want


def _table(path):
    with open(path, newline="") as f:
        return [[r["metric"], r["value"]] for r in csv.DictReader(f)]


def test_evaluate_gives_skysep_evals_table_i_column_for_fixed_and_trained_policies(cli, weights):
    wa, wb = weights
    cases = [
        ([], ["rule-based:X", "random:Y"], 30, 3),
        (["--scenario", str(STEADY)], [f"ppoa2c:X@{wa}", f"ppoa2c:Y@{wb}"], 30, 7),
    ]
    for extra, fleets, episodes, seed in cases:
        ev = cli("eval", *extra, "--a", fleets[0], "--b", fleets[1], "--episodes", str(episodes), "--seed", str(seed))
        want = read_json(ev / "summary.json")
        got = skysep.evaluate(fleets, episodes=episodes, seed=seed, scenario=STEADY if extra else None, threads=2)
        assert got["summary"] == want["summary"], fleets
        assert got["table"] == _table(ev / "summary.csv")
        assert {k: got[k] for k in ("policies", "episodes", "seed", "ppoa2c_actions")} == {
            k: want[k] for k in ("policies", "episodes", "seed", "ppoa2c_actions")
        }
        one = skysep.evaluate(fleets, episodes=episodes, seed=seed, scenario=STEADY if extra else None, threads=1)
        assert one["summary"] == got["summary"], "the thread count changes nothing"
