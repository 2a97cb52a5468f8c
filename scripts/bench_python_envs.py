"""Per-agent-decision speed of skysep's Python environments against BlueSky-Gym's closest one
(MergeEnv-v0), random actions, headless, in one run on one machine (docs/python.md#speed).

    pip install target/wheels/skysep-*.whl bluesky-gym==0.2.0
    python scripts/bench_python_envs.py [--seconds 20] [--json out.json]

skysep: ParallelEnv one episode at a time (a Python dict of actions per step, as PettingZoo
code does) and VectorEnv (256 episodes per call, numpy in and out). BlueSky-Gym's MergeEnv-v0
is single-agent: one decision per env step. Each leg runs for about --seconds; legs alternate
twice and the faster of the two is kept per leg (this 2-core machine is noisy).
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

import skysep


def skysep_parallel(seconds: float) -> tuple[float, int]:
    env = skysep.parallel_env()
    rng = np.random.default_rng(0)
    decisions, seed, t0 = 0, 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        env.reset(seed=seed)
        seed += 1
        while env.agents:
            acts = {a: int(rng.integers(3)) for a in env.agents}
            decisions += len(acts)
            env.step(acts)
    return (time.perf_counter() - t0) / decisions, decisions


def skysep_vector(seconds: float, num_envs: int = 256) -> tuple[float, int]:
    venv = skysep.VectorEnv(num_envs, seed=0)
    rng = np.random.default_rng(0)
    obs = venv.reset()
    decisions, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        decisions += int(obs["decides"].sum())
        obs = venv.step(rng.integers(0, 3, size=obs["decides"].shape))
    return (time.perf_counter() - t0) / decisions, decisions


_merge = []


def bluesky_merge(seconds: float) -> tuple[float, int]:
    if not _merge:  # BlueSky is a process-wide singleton: one env, made once
        import gymnasium as gym
        import bluesky_gym

        bluesky_gym.register_envs()
        _merge.append(gym.make("MergeEnv-v0", render_mode=None))
        _merge[0].reset(seed=0)
        _merge[0].action_space.seed(0)
    env = _merge[0]
    decisions, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        _, _, term, trunc, _ = env.step(env.action_space.sample())
        decisions += 1
        if term or trunc:
            env.reset()
    return (time.perf_counter() - t0) / decisions, decisions


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--json", default=None)
    args = p.parse_args()
    legs = {"skysep ParallelEnv (1 episode)": skysep_parallel, "skysep VectorEnv (256 episodes)": skysep_vector}
    try:
        import bluesky_gym  # noqa: F401

        legs["BlueSky-Gym MergeEnv-v0"] = bluesky_merge
    except ImportError:
        print("bluesky-gym not installed: skysep legs only")
    best: dict[str, tuple[float, int]] = {}
    for rnd in range(2):
        for name, leg in legs.items():
            s, n = leg(args.seconds)
            print(f"round {rnd + 1}: {name}: {s * 1e6:.2f} us per agent decision ({n} decisions)", flush=True)
            if name not in best or s < best[name][0]:
                best[name] = (s, n)
    base = best.get("BlueSky-Gym MergeEnv-v0")
    print("\n| environment | µs per agent decision | decisions/s | vs MergeEnv-v0 |\n|---|---:|---:|---:|")
    for name, (s, _) in best.items():
        ratio = f"{base[0] / s:,.0f}×" if base else "—"
        print(f"| {name} | {s * 1e6:,.2f} | {1 / s:,.0f} | {ratio} |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({k: {"s_per_decision": v[0], "decisions": v[1]} for k, v in best.items()}, f, indent=2)


if __name__ == "__main__":
    main()
