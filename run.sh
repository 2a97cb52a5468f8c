#!/usr/bin/env bash
# The main job. With no arguments: train PPOA2C(X) + PPOA2C(Y) for 2,500 episodes through the
# embedded services (coordinator, two learners, an actor, in one process), with our best
# settings (docs/learning.md), then evaluate 300 held-out episodes.
# Arguments go to `skysep` instead (e.g. `./run.sh eval --a rule-based:X`).
# Installs libtorch into .libtorch/ on first use.
set -euo pipefail
cd "$(dirname "$0")"
source scripts/libtorch.sh
# All binaries: skysep (umbrella), skysep-learner, skysep-coordinator, skysep-actor.
cargo build --release --workspace --bins
if [ $# -eq 0 ]; then
  # The study's settings (docs/experiments/paper.toml, docs/learning.md).
  set -- train --ppo docs/experiments/ppoa2c-best.toml \
    --scenario docs/experiments/frisco-progress.toml --fairness 4 \
    --validate-every 50 --validation-episodes 200
fi
exec target/release/skysep "$@"
