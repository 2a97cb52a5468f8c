#!/usr/bin/env python3
"""Whether two `skysep train` run directories hold the same results, value for value: every
episode record of service/episodes.jsonl (with the policy versions that flew it), episodes.csv
without its timing columns (*_update_ms), validation.csv, eval/summary.json without its wall
times and run paths, and each checkpoint's tensors byte for byte (the safetensors header's
metadata order is a hash map's). Prints what differs; exits 1 if anything does.

    python3 scripts/same_run.py RUN_A RUN_B
"""
import csv
import json
import struct
import sys
from pathlib import Path


def records(run):
    out = {}
    for line in (run / "service/episodes.jsonl").read_text().splitlines():
        e = json.loads(line)
        out[(e["phase"], e["record"]["episode"])] = (e["fleets"], e["versions"], e["record"])
    return out


def table(path, drop):
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    keep = [i for i, h in enumerate(rows[0]) if not h.endswith(drop)]
    return [[r[i] for i in keep] for r in rows]


def summary(run):
    def strip(v):
        if isinstance(v, dict):
            return {k: strip(x) for k, x in v.items() if not k.endswith("wall_s")}
        if isinstance(v, list):
            return [strip(x) for x in v]
        if isinstance(v, str):
            return v.replace(str(run), "RUN")
        return v
    return strip(json.loads((run / "eval/summary.json").read_text()))


def tensors(path):
    b = path.read_bytes()
    n = struct.unpack("<Q", b[:8])[0]
    head = json.loads(b[8 : 8 + n])
    meta = head.pop("__metadata__", {})
    return meta, head, b[8 + n :]


def main():
    a, b = Path(sys.argv[1]), Path(sys.argv[2])
    diffs = []
    ra, rb = records(a), records(b)
    if ra != rb:
        bad = sorted(k for k in ra.keys() | rb.keys() if ra.get(k) != rb.get(k))
        diffs.append(f"episode records differ: {len(bad)} of {len(ra)} (first {bad[:3]})")
    if table(a / "episodes.csv", "_update_ms") != table(b / "episodes.csv", "_update_ms"):
        diffs.append("episodes.csv differs (timing columns left out)")
    for f in ["validation.csv"]:
        if (a / f).exists() and (a / f).read_bytes() != (b / f).read_bytes():
            diffs.append(f"{f} differs")
    if (a / "eval/summary.json").exists() and summary(a) != summary(b):
        diffs.append("eval/summary.json differs (wall times left out)")
    ckpts = sorted(p.name for p in (a / "checkpoints").glob("*.safetensors"))
    for name in ckpts:
        if tensors(a / "checkpoints" / name) != tensors(b / "checkpoints" / name):
            diffs.append(f"checkpoints/{name} differs")
    for d in diffs:
        print(d)
    if not diffs:
        print(f"same: {len(ra)} episode records, episodes.csv, validation.csv, summary.json, "
              f"{len(ckpts)} checkpoints ({', '.join(ckpts)})")
    sys.exit(1 if diffs else 0)


if __name__ == "__main__":
    main()
