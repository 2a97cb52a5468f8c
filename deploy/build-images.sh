#!/usr/bin/env bash
# Builds the three service images from this checkout's release binaries, FROM scratch (no
# registry is needed): skysep/actor, skysep/coordinator, skysep/learner, tag `dev`.
# The learner image carries no libtorch: docker-compose.yml mounts .libtorch/ read-only.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/libtorch.sh
cargo build --release --workspace --bins
for name in actor coordinator learner; do
  bin="skysep-$name"
  ctx="target/images/$name"
  rm -rf "$ctx"
  mkdir -p "$ctx/root/usr/local/bin" "$ctx/root/tmp" "$ctx/root/data"
  cp "target/release/$bin" "$ctx/root/usr/local/bin/"
  # The shared libraries the binary needs, libtorch's own excepted.
  ldd "target/release/$bin" \
    | awk '/=> \// {print $3} /^[[:space:]]*\/lib/ {print $1}' \
    | grep -v -e '/.libtorch/' \
    | while read -r lib; do
        mkdir -p "$ctx/root$(dirname "$lib")"
        cp -L "$lib" "$ctx/root$lib"
      done
  cat > "$ctx/Dockerfile" <<EOF
FROM scratch
COPY root/ /
ENV LD_LIBRARY_PATH=/libtorch/site/torch/lib
WORKDIR /data
ENTRYPOINT ["/usr/local/bin/$bin"]
EOF
  docker build -q -t "skysep/$name:dev" "$ctx"
done
# Certificates for the compose file's identities (kept if they exist; docs/security.md).
target/release/skysep pki dev --out deploy/pki --companies A,B --actors node-1,node-2
docker images 'skysep/*'
