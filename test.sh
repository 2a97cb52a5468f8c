#!/usr/bin/env bash
# All tests (unit, property, integration). Installs libtorch into .libtorch/ on first use.
set -euo pipefail
cd "$(dirname "$0")"
source scripts/libtorch.sh
exec cargo test --workspace "$@"
