#!/usr/bin/env python3
"""A training campaign run as the deployment runs it: separate processes over mutual TLS.

Certificates from `skysep pki dev`; one coordinator (lockstep, fixed pairing), one learner
process per company (PPOA2C, CPU, one libtorch thread, as `skysep train` gives each of four
learners on two cores), ACTORS actor processes. Each learner may start from a checkpoint
(`--init-from DIR`: DIR/NAME.safetensors, e.g. what `skysep imitate` writes under
checkpoints/). While it runs, every process's CPU time and peak resident memory are read from
/proc every 0.2 s, and progress is logged every 30 s. The campaign must finish exactly: its
journal holds every training and evaluation episode once, or the script fails. The learners'
final checkpoints are copied to OUT/checkpoints/NAME.safetensors (what `skysep eval` and
`skysep density` fly), and OUT/campaign.json says what ran and what it cost.

    cargo build --release --workspace --bins
    python3 scripts/tls_campaign.py --scenario docs/experiments/dense-grid-4x4-steady-x5-nmac5.toml \\
        --fleet A=X --fleet B=Y --fleet C=X --fleet D=Y --init-from runs/bc-s0/checkpoints \\
        --seed 0 --fairness 8 --out runs/tls5x-s0

`scripts/component_costs.py` uses `run` for its cases (docs/dense.md#memory-and-time-per-component).
"""

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import time

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), ".."))
BINS = ("skysep", "skysep-coordinator", "skysep-learner", "skysep-actor")
TICK = os.sysconf("SC_CLK_TCK")


def sample(pid):
    """(CPU seconds, peak RSS in MiB) of a live process, or None once it is gone."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        cpu = (int(fields[11]) + int(fields[12])) / TICK
        hwm = 0
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    hwm = int(line.split()[1]) / 1024
        return cpu, hwm
    except (OSError, IndexError, ValueError):
        return None


def wait_for_addr(path, proc, what, timeout=60):
    t0 = time.time()
    while time.time() - t0 < timeout:
        if os.path.exists(path) and os.path.getsize(path) > 0:
            try:
                return json.load(open(path))["grpc"]
            except (json.JSONDecodeError, KeyError):
                pass
        if proc.poll() is not None:
            sys.exit(f"{what} exited with {proc.returncode} before serving; see its log")
        time.sleep(0.05)
    sys.exit(f"{what} did not print its address in {timeout} s")


def check_bins(bins):
    for exe in BINS:
        if not os.path.exists(f"{bins}/{exe}"):
            sys.exit(f"{bins}/{exe} not found: cargo build --release --workspace --bins")


def run(d, scenario, fleets, episodes, evals, bins, actors=2, seed=0, fairness=0.0,
        ppo=None, init_from=None, label=None):
    """Runs one campaign in directory `d` (made fresh). `fleets` is [(name, config)], in the
    scenario's fleet order; `init_from` a directory holding NAME.safetensors per company.
    Returns {"wall_s", "cost": {role: [(cpu_s, peak_mib)] per process}, "journal": records};
    exits with a message if a process fails or the journal is not exact."""
    label = label or os.path.basename(d)
    # Every starting checkpoint is checked before any process starts, so a missing one
    # leaves nothing running.
    init = {}
    for n, _ in fleets:
        if init_from:
            p = os.path.join(init_from, f"{n}.safetensors")
            if not os.path.exists(p):
                sys.exit(f"--init-from: {p} not found")
            init[n] = ["--init-from", p]
    ppo = ppo or os.path.join(ROOT, "docs", "experiments", "ppoa2c-steady.toml")
    shutil.rmtree(d, ignore_errors=True)
    os.makedirs(d)
    actor_names = [f"a{i + 1}" for i in range(actors)]
    subprocess.run(
        [f"{bins}/skysep", "pki", "dev", "--out", f"{d}/pki", "--companies",
         ",".join(n for n, _ in fleets), "--actors", ",".join(actor_names)],
        check=True, stdout=subprocess.DEVNULL)
    with open(f"{d}/campaign.toml", "w") as f:
        f.write(f'scenario = "{os.path.abspath(scenario)}"\nepisodes = {episodes}\n'
                f'eval_episodes = {evals}\nseed = {seed}\npairing = "fixed"\nlockstep = true\n'
                f'fairness = {float(fairness)}\n')
        for n, c in fleets:
            f.write(f'[[fleets]]\nname = "{n}"\npolicy = "ppoa2c"\nconfig = "{c}"\n')
    logs = []

    def spawn(role, args, addr=None):
        log = open(f"{d}/{role}.log", "w")
        logs.append(log)
        stdout = open(addr, "w") if addr else subprocess.DEVNULL
        return subprocess.Popen(args, stdout=stdout, stderr=log)

    t0 = time.time()
    coord = spawn("coordinator",
                  [f"{bins}/skysep-coordinator", "--tls-dir", f"{d}/pki/coordinator",
                   "--campaign", f"{d}/campaign.toml", "--listen", "127.0.0.1:0", "--out",
                   f"{d}/coordinator"],
                  f"{d}/coordinator.addr")
    c_url = "https://" + wait_for_addr(f"{d}/coordinator.addr", coord, "coordinator")
    procs = {"coordinator": [coord], "learner": [], "actor": []}
    for n, c in fleets:
        low = n.lower()
        procs["learner"].append(spawn(
            f"learner-{low}",
            [f"{bins}/skysep-learner", "--tls-dir", f"{d}/pki/learner-{low}", "--fleet", n,
             "--config", c, "--listen", "127.0.0.1:0", "--coordinator", c_url, "--device",
             "cpu", "--threads", "1", "--ppo", ppo, "--checkpoint", f"{d}/{n}.safetensors",
             *init.get(n, [])],
            f"{d}/learner-{low}.addr"))
    for a in actor_names:
        procs["actor"].append(spawn(
            a, [f"{bins}/skysep-actor", "--tls-dir", f"{d}/pki/actor-{a}", "--coordinator",
                c_url, "--slots", "1"]))
    last = {}

    def keep(pid):
        # Both only grow; an exited, not yet reaped process reports no VmHWM.
        s = sample(pid)
        if s:
            c, h = last.get(pid, (0.0, 0.0))
            last[pid] = (max(c, s[0]), max(h, s[1]))

    journal = f"{d}/coordinator/episodes.jsonl"
    last_print = time.time()
    while coord.poll() is None:
        for ps in procs.values():
            for p in ps:
                keep(p.pid)
        check_alive(procs)
        time.sleep(0.2)
        if time.time() - last_print > 30:
            last_print = time.time()
            n = sum(1 for _ in open(journal)) if os.path.exists(journal) else 0
            print(f"  {label}: {n} of {episodes + evals} episodes journaled, "
                  f"{last_print - t0:.0f} s", file=sys.stderr, flush=True)
    wall = time.time() - t0
    for ps in procs.values():
        for p in ps:
            keep(p.pid)
    # SIGTERM: each learner drains and writes its final checkpoint.
    for role in ("learner", "actor"):
        for p in procs[role]:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
    for role in ("learner", "actor"):
        for p in procs[role]:
            try:
                p.wait(timeout=60)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
    for log in logs:
        log.close()
    if coord.returncode != 0:
        sys.exit(f"coordinator exited with {coord.returncode}; see {d}/coordinator.log")
    recs = [json.loads(line) for line in open(journal)]
    train = [r["episode_id"] for r in recs if r["phase"] == "train"]
    ev = [r["episode_id"] for r in recs if r["phase"] == "eval"]
    ids = train + ev
    if not (len(set(ids)) == len(ids) and len(train) == episodes and len(ev) == evals):
        sys.exit(f"{d}: the journal is not exact ({len(train)} train, {len(ev)} eval)")
    cost = {role: [last.get(p.pid, (0.0, 0.0)) for p in ps] for role, ps in procs.items()}
    return {"wall_s": wall, "cost": cost, "journal": recs}


def check_alive(procs):
    """A learner or actor that exits while the coordinator still runs the campaign fails it
    (the coordinator would wait for it until its lease ran out); one that exits as the
    campaign ends does not."""
    for role in ("learner", "actor"):
        for p in procs[role]:
            if p.poll() is None:
                continue
            try:
                procs["coordinator"][0].wait(timeout=5)
                return
            except subprocess.TimeoutExpired:
                pass
            for ps in procs.values():
                for q in ps:
                    if q.poll() is None:
                        q.kill()
            sys.exit(f"a {role} process exited with {p.returncode} during the campaign; "
                     "see its log")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", required=True)
    ap.add_argument("--fleet", action="append", required=True, metavar="NAME=CONFIG",
                    help="a company, in the scenario's fleet order (repeat)")
    ap.add_argument("--init-from", help="directory with each company's NAME.safetensors")
    ap.add_argument("--episodes", type=int, default=2500)
    ap.add_argument("--eval-episodes", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--fairness", type=float, default=0.0)
    ap.add_argument("--ppo", default=os.path.join(ROOT, "docs", "experiments", "ppoa2c-steady.toml"))
    ap.add_argument("--actors", type=int, default=2)
    ap.add_argument("--out", required=True)
    ap.add_argument("--bin-dir", default=os.path.join(ROOT, "target", "release"))
    a = ap.parse_args()
    bins = os.path.abspath(a.bin_dir)
    check_bins(bins)
    fleets = []
    for f in a.fleet:
        name, sep, config = f.partition("=")
        if not sep or not name or not config:
            sys.exit(f"--fleet: {f!r} is not NAME=CONFIG (e.g. A=X)")
        fleets.append((name, config))
    if a.actors < 1:
        sys.exit("--actors: must be at least 1")
    out = os.path.abspath(a.out)
    r = run(out, a.scenario, fleets, a.episodes, a.eval_episodes, bins, a.actors, a.seed,
            a.fairness, os.path.abspath(a.ppo), a.init_from and os.path.abspath(a.init_from))
    os.makedirs(f"{out}/checkpoints", exist_ok=True)
    for n, _ in fleets:
        shutil.copy(f"{out}/{n}.safetensors", f"{out}/checkpoints/{n}.safetensors")
    by_actor = {}
    for rec in r["journal"]:
        if rec["phase"] == "train":
            by_actor[rec["actor"]] = by_actor.get(rec["actor"], 0) + 1
    summary = {
        "scenario": os.path.abspath(a.scenario), "fleets": a.fleet, "seed": a.seed,
        "fairness": a.fairness, "init_from": a.init_from, "episodes": a.episodes,
        "eval_episodes": a.eval_episodes, "actors": a.actors, "exact": True,
        "train_episodes_by_actor": by_actor, "wall_s": round(r["wall_s"], 1),
        "cpu_s": {k: [round(c, 1) for c, _ in v] for k, v in r["cost"].items()},
        "peak_mib": {k: [round(m, 1) for _, m in v] for k, v in r["cost"].items()},
    }
    json.dump(summary, open(f"{out}/campaign.json", "w"), indent=1)
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
