#!/usr/bin/env bash
# Prints the TLS Secrets of a skysep deployment (docs/deploy.md#kubernetes), one per identity
# directory that `skysep pki dev` made: skysep-tls-coordinator, skysep-tls-learner-a, ...,
# skysep-tls-actor-pool. Needs no cluster:
#   deploy/k8s/secrets.sh [--pki DIR] [--companies A,B] | kubectl apply -f -
# Certificates are made once (kept on rerun); keep DIR (it holds the CA's key) off the cluster.
set -euo pipefail
root="$(cd "$(dirname "$0")/../.." && pwd)"
pki="$root/deploy/k8s/pki"
companies=A,B
while [ $# -gt 0 ]; do
  case "$1" in
    --pki) pki="$2"; shift 2 ;;
    --companies) companies="$2"; shift 2 ;;
    *) echo "secrets.sh: unknown argument $1 (--pki DIR, --companies A,B)" >&2; exit 2 ;;
  esac
done
skysep="${SKYSEP_BIN:-$root/target/release/skysep}"
[ -x "$skysep" ] || { echo "secrets.sh: $skysep missing: cargo build --release" >&2; exit 1; }
"$skysep" pki dev --out "$pki" --companies "$companies" --actors pool >&2
for d in "$pki"/*/; do
  name="$(basename "$d")"
  [ -f "$d/cert.pem" ] || continue
  echo "---"
  kubectl create secret generic "skysep-tls-$name" --namespace skysep \
    --from-file=ca.pem="$d/ca.pem" --from-file=cert.pem="$d/cert.pem" --from-file=key.pem="$d/key.pem" \
    --dry-run=client -o yaml
done
