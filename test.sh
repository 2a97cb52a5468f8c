#!/usr/bin/env bash
# All tests (unit, property, integration). Installs libtorch into .libtorch/ and the tests'
# independent readers (TensorBoard) into .tools/ on first use. Tests build in the release
# profile: the same artifacts run.sh and deploy/build-images.sh use, so CI compiles the
# workspace once (plus clippy's check), not three times.
set -euo pipefail
cd "$(dirname "$0")"
source scripts/libtorch.sh
source scripts/test-tools.sh
exec cargo test --workspace --release "$@"
