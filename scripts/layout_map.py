#!/usr/bin/env python3
"""A map of a scenario file's layout: each route drawn in its company's colour with an arrow
for its direction, its bottlenecks (merges and crossings) marked, and the aircraft per
episode in the title. For generated layouts (docs/dense.md#generated-layouts) and any other
scenario file.

    pip install matplotlib
    python3 scripts/layout_map.py docs/experiments/dense-grid-8x8.toml docs/results/dense/dense-grid-8x8.png
"""
import sys
import tomllib

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def main(src, out):
    with open(src, "rb") as f:
        sc = tomllib.load(f)
    wp = {w["name"]: (w["x"] / 1000, w["y"] / 1000) for w in sc["waypoints"]}
    owner = {}
    for k, fl in enumerate(sc["fleets"]):
        for r in fl["routes"]:
            owner[r] = k
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    fig, ax = plt.subplots(figsize=(7, 7))
    for r in sc["routes"]:
        pts = [wp[n] for n in r["waypoints"]]
        c = colours[owner.get(r["name"], 0) % len(colours)] if r["name"] in owner else "0.7"
        ax.plot([p[0] for p in pts], [p[1] for p in pts], color=c, lw=1.6)
        (x0, y0), (x1, y1) = pts[0], pts[1]
        ax.annotate("", xy=((x0 + x1) / 2, (y0 + y1) / 2), xytext=(x0, y0),
                    arrowprops=dict(arrowstyle="->", color=c, lw=1.6))
    bx = [wp[b["waypoint"]] for b in sc.get("bottlenecks", [])]
    ax.scatter([p[0] for p in bx], [p[1] for p in bx], s=12, color="k", zorder=3,
               label=f"{len(bx)} bottlenecks")
    for k, fl in enumerate(sc["fleets"]):
        n = len(fl["routes"]) * fl["aircraft_per_route"]
        ax.plot([], [], color=colours[k % len(colours)],
                label=f"company {fl['name']} ({fl['config']}): {len(fl['routes'])} routes, {n} aircraft")
    total = sum(len(f["routes"]) * f["aircraft_per_route"] for f in sc["fleets"])
    cap = sc.get("observation", {}).get("max_intruders")
    ax.set_title(f"{sc['name']}: {len(sc['routes'])} routes, {total} aircraft per episode"
                 + (f"\nat most {cap} intruders per observation" if cap else ""), fontsize=10)
    ax.set_xlabel("east (km)")
    ax.set_ylabel("north (km)")
    ax.set_aspect("equal")
    ax.legend(loc="upper left", fontsize=7, framealpha=0.9)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    print(f"wrote {out}")


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit("usage: layout_map.py SCENARIO.toml OUT.png")
    main(sys.argv[1], sys.argv[2])
