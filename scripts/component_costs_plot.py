#!/usr/bin/env python3
"""The figure of docs/dense.md#memory-and-time-per-component: each component's CPU per
episode and peak memory against aircraft per episode (four companies) and against companies
(200 aircraft per episode), from the CSV `scripts/component_costs.py` writes.

    pip install matplotlib
    python3 scripts/component_costs_plot.py docs/results/dense/component-costs/costs.csv \
        docs/results/dense/component-costs/costs.png
"""
import csv
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

ROLES = [
    ("coordinator", "the coordinator"),
    ("learner", "one learner (CPU: mean; memory: largest)"),
    ("actor", "the actors (CPU: both together; memory: largest)"),
]


def per_episode_ms(row, role):
    """As the table has it: every actor's CPU, or one learner's, over the episodes."""
    if role == "coordinator":
        return 1000.0 * float(row["coordinator_cpu_s"]) / float(row["episodes"])
    return float(row[f"{role}_cpu_ms_per_episode"])


def panel(ax_cpu, ax_mem, rows, x, xlabel):
    rows = sorted(rows, key=lambda r: float(r[x]))
    xs = [float(r[x]) for r in rows]
    for role, label in ROLES:
        ax_cpu.plot(xs, [per_episode_ms(r, role) for r in rows], marker="o", label=label)
        ax_mem.plot(xs, [float(r[f"{role}_rss_mib"]) for r in rows], marker="o", label=label)
    ax_cpu.set_ylabel("CPU per episode (ms)")
    ax_mem.set_ylabel("peak resident memory (MiB)")
    for ax in (ax_cpu, ax_mem):
        ax.set_xlabel(xlabel)
        ax.set_xscale("log", base=2)
        ax.set_xticks(xs, [f"{v:g}" for v in xs])
        ax.grid(alpha=0.3)
    ax_cpu.set_yscale("log")
    ax_mem.set_yscale("log")


def main(src, out):
    with open(src, newline="") as f:
        rows = list(csv.DictReader(f))
    by_aircraft = [r for r in rows if r["companies"] == "4"]
    by_companies = [r for r in rows if r["aircraft"] == "200"]
    fig, axes = plt.subplots(2, 2, figsize=(10, 8))
    panel(axes[0][0], axes[1][0], by_aircraft, "aircraft", "aircraft per episode (4 companies)")
    panel(axes[0][1], axes[1][1], by_companies, "companies", "companies (200 aircraft per episode)")
    axes[0][0].legend(fontsize=8)
    fig.suptitle("Memory and time per component (campaign CPU / 204 episodes; peak RSS)", fontsize=11)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    print(f"wrote {out}")


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit("usage: component_costs_plot.py COSTS.csv OUT.png")
    main(sys.argv[1], sys.argv[2])
