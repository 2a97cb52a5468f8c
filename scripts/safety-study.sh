#!/usr/bin/env bash
# The campaigns of docs/results/safety/: the rule-based pair and ./run.sh's PPOA2C pair on
# Frisco (docs/experiments/frisco-steady.toml, the scenario ./run.sh trains on) at 1x, 2x and
# 5x traffic, then the report. Each campaign resumes where it stopped if run again.
# Usage: scripts/safety-study.sh [OUT] [which: rule|ppo|ppo1|report ...]  (default: all)
set -euo pipefail
cd "$(dirname "$0")/.."
B=target/release/skysep
OUT=${1:-runs/safety}
shift || true
which=${*:-rule ppo ppo1 report}
W=docs/results/safety/weights/ppoa2c-steady-s0
SC=(--scenario docs/experiments/frisco-steady.toml)
PPO=(--a "ppoa2c:X@$W-A.safetensors" --b "ppoa2c:Y@$W-B.safetensors")
run() { "$B" safety run "${SC[@]}" "$@"; }
for w in $which; do
  case $w in
    rule)
      run --traffic 1 --episodes 1500000 --out "$OUT/rule-x1"
      run --traffic 2 --episodes 200000 --out "$OUT/rule-x2"
      run --traffic 5 --episodes 50000 --out "$OUT/rule-x5" ;;
    ppo)
      run "${PPO[@]}" --traffic 2 --episodes 100000 --out "$OUT/ppoa2c-x2"
      run "${PPO[@]}" --traffic 5 --episodes 20000 --out "$OUT/ppoa2c-x5" ;;
    ppo1)
      run "${PPO[@]}" --traffic 1 --episodes 1000000 --out "$OUT/ppoa2c-x1" ;;
    report)
      "$B" safety report --out docs/results/safety \
        $(for d in rule-x1 rule-x2 rule-x5 ppoa2c-x1 ppoa2c-x2 ppoa2c-x5; do
            [ -f "$OUT/$d/summary.json" ] && echo --run "$OUT/$d"; done) ;;
    *) echo "unknown part: $w (rule, ppo, ppo1, report)" >&2; exit 2 ;;
  esac
done
