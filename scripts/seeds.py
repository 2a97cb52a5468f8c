#!/usr/bin/env python3
"""Table I over seeds: per-run held-out columns, their mean with a 95 % bootstrap interval,
and how many runs meet the paper's numbers (docs/learning.md#a-safe-policy-on-every-seed).

usage: scripts/seeds.py RUN_DIR...   (each as `skysep train` writes it: eval/summary.json,
       eval-final/summary.json when the selected weights were not the final ones)
       scripts/seeds.py --rows RUN_DIR...   one row per setting (runs named <setting>-s<seed>):
       the final weights' mean [95 % bootstrap] per column and how many runs meet the paper

Standard library only, so it runs wherever skysep's outputs are.
"""
import json
import os
import random
import re
import sys

# The paper's Table I column for PPOA2C(X)+PPOA2C(Y), and which way is better.
BAR = {"nmac": (0.22, "le"), "ns": (19.55, "ge"), "ta": (7.23, "le"), "tb": (8.94, "le"), "ft": (80.8, "ge")}
KEYS = list(BAR)
HEAD = {"nmac": "NMAC", "ns": "N_s", "ta": "T̄_A", "tb": "T̄_B", "ft": "F_t"}


def column(path):
    s = json.load(open(path))["summary"]
    f = s["fleets"]
    inf = float("inf")
    return {
        "nmac": s["nmac_total"]["mean"],
        "ns": s["successes"]["mean"],
        "ta": f[0]["mission_time_min"] if f[0]["mission_time_min"] is not None else inf,
        "tb": f[1]["mission_time_min"] if f[1]["mission_time_min"] is not None else inf,
        "ft": s["fairness_pct"] if s["fairness_pct"] is not None else 0.0,
    }


def meets(c, keys):
    return all(c[k] <= BAR[k][0] if BAR[k][1] == "le" else c[k] >= BAR[k][0] for k in keys)


def boot(xs, n=10000, seed=0):
    """Mean and percentile-bootstrap 95 % interval of the mean."""
    rng = random.Random(seed)
    m = sum(xs) / len(xs)
    means = sorted(sum(rng.choice(xs) for _ in xs) / len(xs) for _ in range(n))
    return m, means[int(0.025 * n)], means[int(0.975 * n) - 1]


def load(runs):
    rows = []
    for r in runs:
        sel = os.path.join(r, "eval", "summary.json")
        if not os.path.exists(sel):
            sys.exit(f"{r}: no eval/summary.json (not finished?)")
        fin = os.path.join(r, "eval-final", "summary.json")
        rows.append((os.path.basename(os.path.normpath(r)), column(sel), column(fin if os.path.exists(fin) else sel)))
    return rows


FMT = {"nmac": "%.3f", "ns": "%.2f", "ta": "%.2f", "tb": "%.2f", "ft": "%.1f"}


def by_setting(runs):
    """One line per setting: the final weights' mean and 95 % bootstrap interval per column,
    and how many of its runs meet all five of the paper's numbers, and its NMAC and N_s."""
    groups = {}
    for name, _, f in load(runs):
        setting = re.sub(r"-s[0-9]+$", "", name)
        groups.setdefault(setting, []).append(f)
    print("| setting | runs | " + " | ".join(HEAD[k] for k in KEYS) + " | all five | NMAC & N_s |")
    print("|---" * (len(KEYS) + 4) + "|")
    for setting, cols in groups.items():
        cells = []
        for k in KEYS:
            xs = [c[k] for c in cols]
            none = sum(x == float("inf") for x in xs)
            if none:
                # A company none of whose aircraft arrived has no mission time.
                cells.append(f"— (none arrived in {none} of {len(xs)})")
                continue
            m, lo, hi = boot(xs)
            cells.append(f"{FMT[k] % m} [{FMT[k] % lo}, {FMT[k] % hi}]")
        n5 = sum(meets(c, KEYS) for c in cols)
        n2 = sum(meets(c, ["nmac", "ns"]) for c in cols)
        print(f"| {setting} | {len(cols)} | " + " | ".join(cells) + f" | {n5} of {len(cols)} | {n2} of {len(cols)} |")


def main(runs):
    if not runs:
        sys.exit(__doc__)
    if runs[0] == "--rows":
        return by_setting(runs[1:])
    rows = load(runs)
    fmt = {"nmac": "%.3f", "ns": "%.2f", "ta": "%.2f", "tb": "%.2f", "ft": "%.1f"}
    print("| run | " + " | ".join(HEAD[k] for k in KEYS) + " | all five | final: " + " | ".join(HEAD[k] for k in KEYS) + " | final NMAC & N_s |")
    print("|---" * (2 * len(KEYS) + 3) + "|")
    for name, s, f in rows:
        print(f"| {name} | " + " | ".join(fmt[k] % s[k] for k in KEYS) + f" | {'yes' if meets(s, KEYS) else 'no'} | "
              + " | ".join(fmt[k] % f[k] for k in KEYS) + f" | {'yes' if meets(f, ['nmac', 'ns']) else 'no'} |")
    for label, i in (("selected", 1), ("final", 2)):
        parts = []
        for k in KEYS:
            m, lo, hi = boot([row[i][k] for row in rows])
            parts.append(f"{HEAD[k]} {fmt[k] % m} [{fmt[k] % lo}, {fmt[k] % hi}]")
        print(f"\n{label}, mean [95 % bootstrap] over {len(rows)} runs: " + ", ".join(parts))
    n5 = sum(meets(s, KEYS) for _, s, _ in rows)
    n2 = sum(meets(f, ["nmac", "ns"]) for _, _, f in rows)
    print(f"\nselected weights meeting all five of the paper's numbers: {n5} of {len(rows)}")
    print(f"final weights meeting its NMAC and N_s: {n2} of {len(rows)}")


if __name__ == "__main__":
    main(sys.argv[1:])
