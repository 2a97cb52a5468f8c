#!/usr/bin/env bash
# The compose deployment end to end, on this machine's Docker (docs/deploy.md#the-smoke-test):
# builds the images, runs a short campaign over mutual TLS, and on the way swaps company B's
# learner, kills one actor container and kill -9s and restarts the coordinator; then checks
# the journal holds exactly the campaign's episodes, A's version rose across the swap, and the
# checkpoints are on the volumes. Always tears down (containers and volumes); bounded in time
# (SMOKE_TIMEOUT_S); on failure it says at which stage and shows the containers' last logs.
#   deploy/smoke.sh                 # SMOKE_EPISODES=500 SMOKE_EVAL_EPISODES=20
#   SMOKE_SKIP_BUILD=1 deploy/smoke.sh   # reuse the images
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"
episodes="${SMOKE_EPISODES:-500}"
eval_episodes="${SMOKE_EVAL_EPISODES:-20}"
limit="${SMOKE_TIMEOUT_S:-1200}"
project="skysep-smoke-$$"
skysep="$root/target/release/skysep"
pki="$root/deploy/pki"
work="$(mktemp -d)"
t0=$(date +%s)
stage="build"
log() { echo "[smoke +$(( $(date +%s) - t0 ))s] $*"; }
# docker-compose (v1) where it is installed, else the docker CLI's compose plugin (v2).
if command -v docker-compose >/dev/null 2>&1; then compose=(docker-compose); else compose=(docker compose); fi
dc() { "${compose[@]}" -p "$project" -f deploy/docker-compose.yml "$@"; }

cleanup() {
  rc=$?
  trap - EXIT INT TERM
  [ -n "${watchdog:-}" ] && kill "$watchdog" 2>/dev/null || true
  if [ "$rc" -ne 0 ]; then
    log "FAILED at stage '$stage' (exit $rc); the containers' last lines:"
    dc --profile swap logs --no-color --tail 25 2>&1 | sed 's/^/  /' >&2 || true
  fi
  dc --profile swap down -v --remove-orphans >/dev/null 2>&1 || true
  rm -rf "$work"
  log "torn down (project $project)"
  exit "$rc"
}
trap cleanup EXIT
trap 'log "timed out after ${limit}s"; exit 124' TERM
( sleep "$limit"; kill -TERM $$ 2>/dev/null ) &
watchdog=$!

if [ "${SMOKE_SKIP_BUILD:-0}" != 1 ]; then
  deploy/build-images.sh
fi
[ -x "$skysep" ] || { echo "smoke: $skysep missing (deploy/build-images.sh builds it)" >&2; exit 1; }
docker image inspect skysep/coordinator:dev skysep/learner:dev skysep/actor:dev >/dev/null
log "images: $(docker images --format '{{.Repository}}:{{.Tag}} {{.Size}}' 'skysep/*' | tr '\n' ' ')"

stage="up"
export SKYSEP_EPISODES="$episodes" SKYSEP_EVAL_EPISODES="$eval_episodes"
# Free loopback ports, so this runs beside anything else on the host.
export SKYSEP_COORDINATOR_PORT= SKYSEP_METRICS_PORT= SKYSEP_LEARNER_A_PORT= SKYSEP_LEARNER_B_PORT= SKYSEP_LEARNER_B2_PORT=
dc up -d
port() { dc --profile swap port "$1" "$2" | sed 's/.*://'; }
coord="https://127.0.0.1:$(port coordinator 50050)"
learner_a="https://127.0.0.1:$(port learner-a 50051)"
ops=(--tls-dir "$pki/operator-ops")
status() { "$skysep" status "${ops[@]}" --timeout-s 3 "$@" 2>/dev/null; }
field() { python3 -c "import json,sys; d=json.load(sys.stdin); print($1)"; }
done_count() { status --coordinator "$coord" | field "d['coordinator']['episodes_done']" || echo -1; }
a_version() { status --learner "A=$learner_a" | field "d['learners']['A']['version']"; }
# Waits until the campaign has reported at least $1 episodes; fails if it finished first.
wait_done() {
  while :; do
    n=$(done_count)
    [ "$n" -ge "$1" ] && break
    sleep 1
  done
  [ "$n" -lt "$((episodes + eval_episodes))" ] \
    || { echo "smoke: the campaign finished before stage '$stage'; raise SMOKE_EPISODES" >&2; exit 1; }
  log "$n episodes reported"
}
log "up: coordinator $coord, learner A $learner_a, actors $(dc ps -q actor | wc -l)"

stage="swap company B's learner"
wait_done $((episodes / 5))
version_before=$(a_version)
dc --profile swap up -d --no-deps learner-b2
until status --coordinator "$coord" | field "[l['address'] for l in d['coordinator']['learners'] if l['fleet']=='B'][0]" | grep -q learner-b2; do
  sleep 1
done
log "B is served by learner-b2 (A at version $version_before)"

stage="kill an actor"
wait_done $((2 * episodes / 5))
victim=$(dc ps -q actor | awk "NR == 1")
docker kill "$victim" >/dev/null
log "killed actor container ${victim:0:12}"

stage="kill -9 and restart the coordinator"
wait_done $((3 * episodes / 5))
dc kill -s SIGKILL coordinator >/dev/null 2>&1
log "coordinator killed"
dc start coordinator >/dev/null 2>&1
# A restarted container gets a new free host port.
coord="https://127.0.0.1:$(port coordinator 50050)"
cid=$(dc ps -q coordinator)
until n=$(done_count) && [ "$n" -ge 0 ]; do
  [ "$(docker inspect -f '{{.State.Status}}' "$cid")" = exited ] && break
  sleep 0.5
done
log "coordinator back at $coord: ${n} episodes in its journal"

stage="finish"
while [ "$(docker inspect -f '{{.State.Status}}' "$cid")" != exited ]; do sleep 2; done
code=$(docker inspect -f '{{.State.ExitCode}}' "$cid")
[ "$code" = 0 ] || { echo "smoke: the coordinator exited $code" >&2; exit 1; }
log "campaign finished"

stage="check"
docker cp "$cid:/data/episodes.jsonl" "$work/episodes.jsonl"
"$skysep" journal check "$work/episodes.jsonl" --seed 0 --episodes "$episodes" --eval-episodes "$eval_episodes"
version_after=$(a_version)
[ "$version_after" -gt "$version_before" ] \
  || { echo "smoke: A's version did not rise across the swap ($version_before → $version_after)" >&2; exit 1; }
log "A's version $version_before → $version_after"
for c in "learner-a:/data/A.safetensors" "learner-b2:/data/B2.safetensors" "learner-b:/data/B.safetensors"; do
  svc="${c%%:*}"; file="${c#*:}"
  docker cp "$(dc --profile swap ps -q "$svc"):$file" "$work/ckpt"
  [ -s "$work/ckpt" ] || { echo "smoke: $svc wrote no $file" >&2; exit 1; }
  log "checkpoint $svc $file: $(stat -c %s "$work/ckpt") bytes on its volume"
  rm -f "$work/ckpt"
done
# Episodes each learner refused as stale (policy lag), of all it was offered.
for l in "A learner-a 50051" "B learner-b 50052" "B learner-b2 50053"; do
  set -- $l
  status --learner "$1=https://127.0.0.1:$(port "$2" "$3")" \
    | field "(lambda l: f\"$2: version {l['version']}, episodes accepted {l['episodes_accepted']}, stale {l['episodes_stale']} ({100*l['episodes_stale']/max(1,l['episodes_accepted']+l['episodes_stale']):.1f} %)\")(d['learners']['$1'])" \
    | while read -r line; do log "$line"; done
done
stage="done"
log "PASSED: $episodes + $eval_episodes episodes exactly, through a swap, an actor kill and a coordinator restart, in $(( $(date +%s) - t0 ))s"
