#!/usr/bin/env bash
# All tests (unit, property, integration). Installs libtorch into .libtorch/ and the tests'
# independent readers (TensorBoard) into .tools/ on first use.
set -euo pipefail
cd "$(dirname "$0")"
source scripts/libtorch.sh
source scripts/test-tools.sh
exec cargo test --workspace "$@"
