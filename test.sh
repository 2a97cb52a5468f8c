#!/usr/bin/env bash
# All tests (unit, property, integration, then the Python package's). Installs libtorch into
# .libtorch/, the tests' independent readers (TensorBoard) into .tools/ and the Python test
# tools into .tools/python/ on first use. Tests build in the release
# profile: the same artifacts run.sh and deploy/build-images.sh use, so CI compiles the
# workspace once (plus clippy's check), not three times.
set -euo pipefail
cd "$(dirname "$0")"
source scripts/libtorch.sh
source scripts/test-tools.sh
cargo test --workspace --release "$@"
# The wheel, built into target/wheels/ and tested from there (docs/python.md#tests).
exec scripts/python-tests.sh
