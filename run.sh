#!/usr/bin/env bash
# The main job. With no arguments: train PPOA2C(X) + PPOA2C(Y) for 2,500 episodes through the
# embedded services (coordinator, two learners, an actor, in one process), with the shipped
# settings (docs/learning.md#a-safe-policy-on-every-seed), then evaluate 300 held-out episodes.
# Arguments go to `skysep` instead (e.g. `./run.sh eval --a rule-based:X`).
# Installs libtorch into .libtorch/ on first use.
set -euo pipefail
cd "$(dirname "$0")"
source scripts/libtorch.sh
# All binaries: skysep (umbrella), skysep-learner, skysep-coordinator, skysep-actor.
cargo build --release --workspace --bins
if [ $# -eq 0 ]; then
  # The shipped settings (docs/learning.md#a-safe-policy-on-every-seed): one update per 4
  # episodes with the KL stop, progress shaping 1, fairness kappa 8; the final weights are
  # evaluated (training converges, so no checkpoint is picked: --validate-every 50 would).
  set -- train --ppo docs/experiments/ppoa2c-steady.toml \
    --scenario docs/experiments/frisco-steady.toml --fairness 8 --validate-every 0
fi
exec target/release/skysep "$@"
