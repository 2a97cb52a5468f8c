# Sourced by test.sh: the independent readers the tests check skysep's outputs with:
# PyPI's tensorboard in .tools/ (git-ignored; its own event-file reader,
# docs/observability.md#tensorboard), PyPI's kubernetes-validate (the Kubernetes API schemas,
# offline, for the rendered manifests) and scipy (the safety intervals' quantiles,
# docs/safety.md) in the same venv, and a headless Chromium (the dashboard
# test; Debian's package, installed with apt-get where it is missing). Exports
# SKYSEP_TEST_PYTHON, SKYSEP_KUBERNETES_VALIDATE and SKYSEP_CHROMIUM. Idempotent; the first run
# downloads ~100 MB (+ Chromium).
_skysep_root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
SKYSEP_TENSORBOARD_VERSION=2.20.0
SKYSEP_KUBERNETES_VALIDATE_VERSION=1.37.0
SKYSEP_SCIPY_VERSION=1.16.3
_venv="$_skysep_root/.tools/venv"
_stamp="$_skysep_root/.tools/installed-tensorboard-$SKYSEP_TENSORBOARD_VERSION-kubernetes-validate-$SKYSEP_KUBERNETES_VALIDATE_VERSION-scipy-$SKYSEP_SCIPY_VERSION"
if [ ! -f "$_stamp" ] || [ ! -x "$_venv/bin/python" ]; then
  echo "skysep: installing tensorboard $SKYSEP_TENSORBOARD_VERSION, kubernetes-validate $SKYSEP_KUBERNETES_VALIDATE_VERSION and scipy $SKYSEP_SCIPY_VERSION into .tools/ (test readers) ..." >&2
  py=$(command -v python3 || command -v python) || { echo "skysep: python3 is needed for the test readers" >&2; return 1 2>/dev/null || exit 1; }
  rm -rf "$_venv"
  "$py" -m venv "$_venv" >&2 \
    && "$_venv/bin/python" -m pip install --quiet --no-input --disable-pip-version-check "tensorboard==$SKYSEP_TENSORBOARD_VERSION" \
      "kubernetes-validate==$SKYSEP_KUBERNETES_VALIDATE_VERSION" "scipy==$SKYSEP_SCIPY_VERSION" >&2 \
    || { echo "skysep: installing tensorboard==$SKYSEP_TENSORBOARD_VERSION kubernetes-validate==$SKYSEP_KUBERNETES_VALIDATE_VERSION scipy==$SKYSEP_SCIPY_VERSION failed" >&2; return 1 2>/dev/null || exit 1; }
  touch "$_stamp"
fi
export SKYSEP_TEST_PYTHON="$_venv/bin/python"
export SKYSEP_KUBERNETES_VALIDATE="$_venv/bin/kubernetes-validate"
_chromium=$(command -v chromium || command -v chromium-browser || command -v google-chrome || true)
if [ -z "$_chromium" ]; then
  echo "skysep: installing chromium (Debian) for the dashboard test ..." >&2
  if [ "$(id -u)" = 0 ]; then _sudo=""; else _sudo="sudo"; fi
  { $_sudo apt-get update -qq && DEBIAN_FRONTEND=noninteractive $_sudo apt-get install -y -qq chromium; } >&2 \
    || { echo "skysep: installing chromium failed; the dashboard test needs a headless Chromium (set SKYSEP_CHROMIUM)" >&2; return 1 2>/dev/null || exit 1; }
  _chromium=$(command -v chromium)
fi
export SKYSEP_CHROMIUM="${SKYSEP_CHROMIUM:-$_chromium}"
unset _chromium _sudo
unset _venv _stamp
