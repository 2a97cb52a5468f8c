#!/usr/bin/env python3
"""Memory and CPU time of each service component against aircraft and companies
(docs/dense.md#memory-and-time-per-component).

For each case a grid layout is generated (`skysep scenario generate --layout grid`, 4 x 4
corridors, `--companies N`, `--aircraft-per-route K`), and a campaign is run as separate
processes over mutual TLS, as the deployment runs it: certificates from `skysep pki dev`, one
coordinator, one learner per company (PPOA2C, CPU, one thread), ACTORS actor processes. While
it runs every process's CPU time (utime + stime) and peak resident memory (VmHWM) are read
from /proc every 0.2 s; the campaign must finish exactly (its journal holds every training
and evaluation episode once). Writes OUT/costs.csv and OUT/costs.md and prints the table.

    cargo build --release --workspace --bins
    python3 scripts/component_costs.py [--out runs/component-costs] [--episodes 40]
        [--cases 4x5,4x25,4x100,4x400,2x25,8x25] [--actors 2]

A case `NxK` is N companies and K aircraft per corridor (8 corridors, so 8 K aircraft per
episode).
"""

import argparse
import csv
import os
import shutil
import subprocess
import sys
import tomllib

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import tls_campaign  # noqa: E402

ROOT = tls_campaign.ROOT
B = os.path.join(ROOT, "target", "release")  # --bin-dir


def run_case(out, companies, per_route, episodes, evals, actors):
    d = os.path.join(out, f"{companies}x{per_route}")
    shutil.rmtree(d, ignore_errors=True)
    os.makedirs(d)
    scenario = os.path.join(d, "scenario.toml")
    subprocess.run(
        [f"{B}/skysep", "scenario", "generate", "--layout", "grid", "--rows", "4", "--cols", "4",
         "--spacing-m", "2000", "--companies", str(companies), "--aircraft-per-route",
         str(per_route), "--slots", str(2 * per_route + 1), "--interval-s", "5",
         "--max-intruders", "8", "--out", scenario],
        check=True, stdout=subprocess.DEVNULL)
    # The generator keeps Frisco's 1,080 s horizon; lengthen it by the launch window (slots
    # 5 s apart, rounded up to whole 3 s steps) so the last aircraft launched has the time to
    # fly that the first has, as `skysep density` does for its multiples.
    text = open(scenario).read()
    window = 3 * -(-(2 * per_route + 1) * 5 // 3)
    if "horizon_s = 1080.0" not in text:
        sys.exit(f"{scenario}: expected the generator's horizon_s = 1080.0")
    open(scenario, "w").write(text.replace("horizon_s = 1080.0", f"horizon_s = {1080 + window}.0"))
    sc = tomllib.load(open(scenario, "rb"))
    fleets = [(f["name"], f["config"]) for f in sc["fleets"]]
    aircraft = sum(f["aircraft_per_route"] * len(f["routes"]) for f in sc["fleets"])
    r = tls_campaign.run(f"{d}/campaign", scenario, fleets, episodes, evals, B, actors,
                         label=f"{companies}x{per_route}")
    wall = r["wall_s"]

    def agg(role):
        xs = r["cost"][role]
        return (sum(x[0] for x in xs) / len(xs), max(x[1] for x in xs))

    row = {"companies": companies, "aircraft": aircraft, "episodes": episodes + evals,
           "wall_s": round(wall, 1)}
    for role in ("coordinator", "learner", "actor"):
        cpu, rss = agg(role)
        row[f"{role}_cpu_s"] = round(cpu, 2)
        row[f"{role}_rss_mib"] = round(rss, 1)
    # Every actor's CPU for one episode (the simulation's cost), and one learner's.
    row["actor_cpu_ms_per_episode"] = round(1e3 * row["actor_cpu_s"] * actors / (episodes + evals), 1)
    row["learner_cpu_ms_per_episode"] = round(1e3 * row["learner_cpu_s"] / (episodes + evals), 1)
    return row


def main():
    global B
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="runs/component-costs")
    ap.add_argument("--episodes", type=int, default=40, help="training episodes per case")
    ap.add_argument("--eval-episodes", type=int, default=4)
    ap.add_argument("--cases", default="4x5,4x25,4x100,4x400,2x25,8x25")
    ap.add_argument("--actors", type=int, default=2)
    ap.add_argument("--bin-dir", default=B, help="where the four binaries are")
    a = ap.parse_args()
    B = os.path.abspath(a.bin_dir)
    tls_campaign.check_bins(B)
    out = os.path.abspath(a.out)
    os.makedirs(out, exist_ok=True)
    rows = []
    for case in a.cases.split(","):
        try:
            n, k = (int(x) for x in case.split("x"))
        except ValueError:
            sys.exit(f"--cases: {case!r} is not COMPANIESxAIRCRAFT_PER_CORRIDOR (e.g. 4x25)")
        print(f"case {case}: {n} companies, {8 * k} aircraft per episode ...", file=sys.stderr,
              flush=True)
        rows.append(run_case(out, n, k, a.episodes, a.eval_episodes, a.actors))
        print(f"  {rows[-1]}", file=sys.stderr, flush=True)
    with open(f"{out}/costs.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    lines = [
        "| companies | aircraft per episode | wall (s) | coordinator CPU (s) | coordinator peak RSS "
        "(MiB) | learner CPU (s, mean) | learner peak RSS (MiB, max) | actor CPU (s, mean) | "
        "actor peak RSS (MiB, max) | actor CPU per episode (ms) | learner CPU per episode (ms) |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['companies']} | {r['aircraft']} | {r['wall_s']} | {r['coordinator_cpu_s']} | "
            f"{r['coordinator_rss_mib']} | {r['learner_cpu_s']} | {r['learner_rss_mib']} | "
            f"{r['actor_cpu_s']} | {r['actor_rss_mib']} | {r['actor_cpu_ms_per_episode']} | "
            f"{r['learner_cpu_ms_per_episode']} |")
    lines.append("")
    lines.append(f"({a.episodes} training + {a.eval_episodes} evaluation episodes per case, "
                 f"{a.actors} actor processes, mutual TLS; every journal exact.)")
    open(f"{out}/costs.md", "w").write("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
