#!/usr/bin/env bash
# The Python package's tests (docs/python.md#tests), run by ./test.sh after the Rust tests:
# builds the abi3 wheel with maturin into target/wheels/ (maturin's default), installs it into
# .tools/python/ (a git-ignored venv with python/requirements-test.txt, made on first use) and
# runs python/tests against it and against target/release/skysep (the command line it must
# agree with). Offline after the first run.
set -euo pipefail
cd "$(dirname "$0")/.."
venv=.tools/python
stamp="$venv/installed-$(sha256sum python/requirements-test.txt | cut -c1-16)"
if [ ! -f "$stamp" ] || [ ! -x "$venv/bin/python" ]; then
  echo "skysep: installing the Python test tools (python/requirements-test.txt) into $venv/ ..." >&2
  py=$(command -v python3 || command -v python) || { echo "skysep: python3 is needed for the Python package's tests" >&2; exit 1; }
  rm -rf "$venv"
  "$py" -m venv "$venv"
  "$venv/bin/python" -m pip install --quiet --no-input --disable-pip-version-check -r python/requirements-test.txt \
    || { echo "skysep: installing python/requirements-test.txt into $venv failed" >&2; exit 1; }
  touch "$stamp"
fi
echo "skysep: building the wheel (maturin) into target/wheels/ ..." >&2
rm -f target/wheels/skysep-*.whl
"$venv/bin/maturin" build --release --strip --locked --manifest-path python/Cargo.toml --interpreter "$venv/bin/python" >&2
wheel=$(ls target/wheels/skysep-*.whl)
"$venv/bin/python" -m pip install --quiet --no-input --disable-pip-version-check --force-reinstall --no-deps "$wheel"
# The wheel on its own: a fresh venv, pip resolving its declared dependencies, one episode.
fresh=$(mktemp -d)
trap 'rm -rf "$fresh"' EXIT
"$venv/bin/python" -m venv "$fresh"
"$fresh/bin/python" -m pip install --quiet --no-input --disable-pip-version-check "$wheel" \
  -c python/requirements-test.txt
(cd "$fresh" && "$fresh/bin/python" - <<'PY'
import skysep

env = skysep.parallel_env()
env.reset(seed=0)
while env.agents:
    env.step({a: 1 for a in env.agents})
r = env.record()
assert r["steps"] > 0 and sum(f["aircraft"] for f in r["fleets"]) == 20, r
print("skysep", skysep.__version__, "from a fresh venv: one episode,", r["steps"], "steps,", r["nmac_total"], "NMACs")
PY
)
# Tests import the installed wheel, not the source tree.
cd python/tests
SKYSEP_BIN="${SKYSEP_BIN:-$PWD/../../target/release/skysep}" "../../$venv/bin/python" -m pytest -q -p no:cacheprovider .
