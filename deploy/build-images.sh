#!/usr/bin/env bash
# Builds the three service images from this checkout's release binaries, FROM scratch (no
# registry is needed): skysep/actor, skysep/coordinator, skysep/learner, tag `dev`, and the
# certificates deploy/docker-compose.yml mounts (deploy/pki/, kept when they exist).
# - actor, coordinator: the stripped binary and the few system libraries it links.
# - learner: the same, plus the libraries of PyPI's torch wheel (libtorch and the CUDA 13
#   libraries it links and loads), so it needs nothing from the checkout or the host: it runs
#   on CPU anywhere and on CUDA where the host has the NVIDIA driver and container toolkit
#   (docker-compose.gpu.yml). The libraries are the base image skysep/learner-libtorch:<torch
#   version>, built when missing (`docker rmi` it to rebuild). Sizes: docs/deploy.md#images.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/libtorch.sh
cargo build --release --workspace --bins
site="$LIBTORCH/.."
for name in actor coordinator learner; do
  bin="skysep-$name"
  ctx="target/images/$name"
  rm -rf "$ctx"
  mkdir -p "$ctx/root/usr/local/bin" "$ctx/root/tmp" "$ctx/root/data" "$ctx/lib"
  # Debug line tables stay in target/release; the image gets the stripped binary.
  strip -o "$ctx/root/usr/local/bin/$bin" "target/release/$bin"
  # The system libraries the binary links (the wheel's are copied whole below).
  ldd "target/release/$bin" \
    | awk '/=> \// {print $3} /^[[:space:]]*\/lib/ {print $1}' \
    | grep -v -e '/.libtorch/' \
    | while read -r lib; do
        mkdir -p "$ctx/root$(dirname "$lib")"
        cp -L "$lib" "$ctx/root$lib"
      done
  if [ "$name" = learner ]; then
    # The wheel's libraries (3.6 GB) are a base image of their own, built once per torch
    # version: a new learner binary then sends the Docker daemon a few MB, not the libraries.
    base="skysep/learner-libtorch:$SKYSEP_TORCH_VERSION"
    if ! docker image inspect "$base" >/dev/null 2>&1; then
      bctx="target/images/learner-libtorch"
      rm -rf "$bctx"
      # The wheel's layout is kept (libtorch finds the CUDA libraries as ../../nvidia/*/lib);
      # hard links, not copies, where the file system allows.
      mkdir -p "$bctx/lib/libtorch/site/torch"
      cp -al "$site/torch/lib" "$bctx/lib/libtorch/site/torch/lib" 2>/dev/null \
        || cp -a "$site/torch/lib" "$bctx/lib/libtorch/site/torch/lib"
      rm -f "$bctx/lib/libtorch/site/torch/lib/libtorch_python.so"
      cp -al "$site/nvidia" "$bctx/lib/libtorch/site/nvidia" 2>/dev/null \
        || cp -a "$site/nvidia" "$bctx/lib/libtorch/site/nvidia"
      printf 'FROM scratch\nCOPY lib/ /\n' > "$bctx/Dockerfile"
      docker build -q -t "$base" "$bctx" >/dev/null
      rm -rf "$bctx"
    fi
    from="$base"
  else
    from="scratch"
  fi
  cat > "$ctx/Dockerfile" <<DOCKERFILE
FROM $from
COPY root/ /
ENV LD_LIBRARY_PATH=/libtorch/site/torch/lib
WORKDIR /data
ENTRYPOINT ["/usr/local/bin/$bin"]
DOCKERFILE
  docker build -q -t "skysep/$name:dev" "$ctx" >/dev/null
done
# Certificates for the compose file's identities (kept if they exist; docs/security.md): one
# pool certificate for every actor replica.
target/release/skysep pki dev --out deploy/pki --companies A,B --actors pool
docker images --format '{{.Repository}}:{{.Tag}}\t{{.Size}}' 'skysep/*'
