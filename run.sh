#!/usr/bin/env bash
# The main job. With no arguments: train PPOA2C(X) + PPOA2C(Y) for 2,500 episodes in one
# process, then evaluate 300 held-out episodes (see README). Arguments go to `skysep`.
# Installs libtorch into .libtorch/ on first use.
set -euo pipefail
cd "$(dirname "$0")"
source scripts/libtorch.sh
# All binaries: skysep (umbrella), skysep-learner, skysep-coordinator, skysep-actor.
cargo build --release --workspace --bins
exec target/release/skysep "$@"
