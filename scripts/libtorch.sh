# Sourced by run.sh, test.sh and .ci/run: makes sure libtorch (PyPI's torch 2.11.0 wheel,
# with the CUDA 13.0 libraries it depends on) is in .libtorch/ (git-ignored), and exports
# LIBTORCH for tch's build. Idempotent; the first run downloads ~3 GB.
_skysep_root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
SKYSEP_TORCH_VERSION=2.11.0
_site="$_skysep_root/.libtorch/site"
_stamp="$_skysep_root/.libtorch/installed-$SKYSEP_TORCH_VERSION"
if [ ! -f "$_stamp" ] || [ ! -f "$_site/torch/lib/libtorch_cpu.so" ]; then
  echo "skysep: installing torch $SKYSEP_TORCH_VERSION (libtorch) into .libtorch/ ..." >&2
  py=$(command -v python3 || command -v python) || { echo "skysep: python3 with pip is needed to fetch libtorch" >&2; return 1 2>/dev/null || exit 1; }
  rm -rf "$_site"
  mkdir -p "$_skysep_root/.libtorch"
  "$py" -m pip install --quiet --no-input --disable-pip-version-check --target "$_site" "torch==$SKYSEP_TORCH_VERSION" >&2 \
    || { echo "skysep: pip install torch==$SKYSEP_TORCH_VERSION failed" >&2; return 1 2>/dev/null || exit 1; }
  touch "$_stamp"
fi
export LIBTORCH="$_site/torch"
unset _site _stamp
