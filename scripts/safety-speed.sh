#!/usr/bin/env bash
# Evaluation speed of the PPOA2C pair one episode at a time against batched (lanes), and of
# the rule-based pair, alternating in one run (docs/results/safety/README.md#speed).
# Usage: scripts/safety-speed.sh [SKYSEP] [OLD_SKYSEP] — OLD_SKYSEP, if given, is a build
# from before the batch-independent kernel, run one episode at a time beside the others.
set -euo pipefail
cd "$(dirname "$0")/.."
B=${1:-target/release/skysep}
OLD=${2:-}
W=docs/results/safety/weights/ppoa2c-steady-s0
PPO=(--scenario docs/experiments/frisco-steady.toml --a "ppoa2c:X@$W-A.safetensors" --b "ppoa2c:Y@$W-B.safetensors")
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
leg() { # label binary args...
  local label=$1 bin=$2; shift 2
  rm -rf "$tmp/c"
  local line
  line=$(RUST_LOG=warn "$bin" safety run --out "$tmp/c" "$@" | grep "episodes/s")
  echo "$label: $line"
}
for round in 1 2 3; do
  [ -n "$OLD" ] && leg "ppoa2c pair, before (one at a time)" "$OLD" "${PPO[@]}" --episodes 4000 --lanes 1
  leg "ppoa2c pair, one at a time (--lanes 1)" "$B" "${PPO[@]}" --episodes 4000 --lanes 1
  leg "ppoa2c pair, batched (--lanes 32)" "$B" "${PPO[@]}" --episodes 4000
  leg "rule-based pair" "$B" --scenario docs/experiments/frisco-steady.toml --episodes 20000
done
