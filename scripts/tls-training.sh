#!/usr/bin/env bash
# PPOA2C(X) + PPOA2C(Y) trained as separate processes over mutual TLS (docs/security.md):
# certificates from `skysep pki dev`, a coordinator, two learners, two actors; 2,500 training
# and 300 held-out evaluation episodes through the services, then the evaluation summarised
# from the coordinator's journal, and each learner's stale refusals from its Info.
# Usage: scripts/tls-training.sh [OUT] (default runs/tls-training); LOCKSTEP=false lets actors
# run ahead of the learners (bounded by the policy lag), ACTORS and SLOTS set how many run;
# PRIVATE=A keeps company A's weights with its learner (docs/privacy.md: its learner runs
# with --private and decides A's aircraft through Act).
set -euo pipefail
cd "$(dirname "$0")/.."
B=target/release
D=${1:-runs/tls-training}
EPISODES=${EPISODES:-2500}
EVAL=${EVAL:-300}
LOCKSTEP=${LOCKSTEP:-true}
ACTORS=${ACTORS:-2}
SLOTS=${SLOTS:-1}
PRIVATE=${PRIVATE:-}
rm -rf "$D" && mkdir -p "$D"
$B/skysep pki dev --out "$D/pki" --companies A,B --actors "$(seq -s, -f 'a%g' "$ACTORS")" > /dev/null
cat > "$D/campaign.toml" <<TOML
scenario = "$PWD/docs/experiments/frisco-follower-pending.toml"
episodes = $EPISODES
eval_episodes = $EVAL
seed = 0
pairing = "fixed"
lockstep = $LOCKSTEP
[[fleets]]
name = "A"
policy = "ppoa2c"
config = "X"
weights = "$([ "$PRIVATE" = A ] && echo private || echo shared)"
[[fleets]]
name = "B"
policy = "ppoa2c"
config = "Y"
TOML
t0=$(date +%s.%N)
$B/skysep-coordinator --tls-dir "$D/pki/coordinator" --campaign "$D/campaign.toml" \
  --listen 127.0.0.1:0 --out "$D/coordinator" > "$D/coordinator.addr" 2> "$D/coordinator.log" &
CP=$!
for _ in $(seq 100); do [ -s "$D/coordinator.addr" ] && break; sleep 0.1; done
C="https://$(python3 -c 'import json,sys; print(json.load(open(sys.argv[1]))["grpc"])' "$D/coordinator.addr")"
for f in A:X:a B:Y:b; do
  IFS=: read -r fleet config low <<< "$f"
  priv=(); [ "$PRIVATE" = "$fleet" ] && priv=(--private)
  $B/skysep-learner "${priv[@]}" --tls-dir "$D/pki/learner-$low" --fleet "$fleet" --config "$config" \
    --listen 127.0.0.1:0 --coordinator "$C" --device cpu --threads 1 \
    --ppo docs/experiments/ppoa2c-best.toml --checkpoint "$D/$fleet.safetensors" \
    > "$D/learner-$low.addr" 2> "$D/learner-$low.log" &
done
for a in $(seq -f 'a%g' "$ACTORS"); do
  $B/skysep-actor --tls-dir "$D/pki/actor-$a" --coordinator "$C" --slots "$SLOTS" 2> "$D/$a.log" &
done
wait $CP
t1=$(date +%s.%N)
for low in a b; do
  L="https://$(python3 -c 'import json,sys; print(json.load(open(sys.argv[1]))["grpc"])' "$D/learner-$low.addr")"
  $B/skysep status --tls-dir "$D/pki/operator-ops" --learner "${low^^}=$L" > "$D/learner-$low.status.json"
done
kill $(jobs -p) 2> /dev/null || true; wait 2> /dev/null || true
python3 - "$D/coordinator/episodes.jsonl" "$t0" "$t1" "$D" <<'PY'
import json, statistics, sys
recs = [json.loads(l) for l in open(sys.argv[1])]
for low in "ab":
    for f, l in json.load(open(f"{sys.argv[4]}/learner-{low}.status.json"))["learners"].items():
        offered = l["episodes_accepted"] + l["episodes_stale"]
        print(f"learner {f}: version {l['version']}, accepted {l['episodes_accepted']}, "
              f"stale {l['episodes_stale']} ({100 * l['episodes_stale'] / max(1, offered):.2f} % of {offered})")
tr = [r for r in recs if r["phase"] == "train"]
ev = [r["record"] for r in recs if r["phase"] == "eval"]
ns = [sum(f["successes"] for f in r["fleets"]) for r in ev]
nmac = statistics.mean(r["nmac_total"] for r in ev)
def t(i):
    s = sum(r["fleets"][i]["successes"] for r in ev)
    return sum(r["fleets"][i]["mission_time_sum_s"] for r in ev) / max(s, 1) / 60
actors = {a: sum(1 for r in tr if r["actor"] == a) for a in sorted({r["actor"] for r in tr})}
print(f"train {len(tr)} episodes by {actors}; eval {len(ev)} held-out episodes")
print(f"NMAC {nmac:.3f} per episode, N_s {statistics.mean(ns):.2f} +- {statistics.pstdev(ns):.2f}, "
      f"T_A {t(0):.2f} min, T_B {t(1):.2f} min; wall {float(sys.argv[3]) - float(sys.argv[2]):.1f} s "
      f"(paper's bar: N_s >= 19.55, NMAC <= 0.22)")
PY
