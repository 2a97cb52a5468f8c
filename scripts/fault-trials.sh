#!/usr/bin/env bash
# Fault trials by hand on the release binaries (./run.sh --help builds them), on 127.0.0.1:
# a full disk under a learner's checkpoints and under the coordinator's journal (64 KiB
# tmpfs mounts: needs root), a learner kill -9 and restart in place under load, and a torn
# journal tail. Prints what happened; docs/service.md#the-chaos-test has one run's figures.
set -u
B="$(cd "$(dirname "$0")/.." && pwd)/target/release"
D=/tmp/byhand; rm -rf $D; mkdir -p $D
export RUST_LOG=info
camp() { cat > $1 <<EOF
episodes = $2
eval_episodes = 0
seed = 1
[[fleets]]
name = "A"
policy = "ppoa2c"
config = "X"
[[fleets]]
name = "B"
policy = "ppoa2c"
config = "Y"
EOF
}
addr() { for i in $(seq 100); do a=$(head -1 $1 2>/dev/null | sed -n 's/.*"grpc":"\([^"]*\)".*/\1/p'); [ -n "$a" ] && { echo http://$a; return; }; sleep 0.1; done; }
cleanup() { kill -9 $(jobs -p) 2>/dev/null; wait 2>/dev/null; }

echo "== 1. full disk under the learner's checkpoints (64 KiB tmpfs)"
mkdir -p /tmp/tiny; mountpoint -q /tmp/tiny || mount -t tmpfs -o size=64k tmpfs /tmp/tiny; rm -f /tmp/tiny/*
camp $D/c1.toml 3000
$B/skysep-coordinator --insecure --campaign $D/c1.toml --listen 127.0.0.1:0 --out $D/o1 > $D/c1.addr 2> $D/c1.log &
C=$(addr $D/c1.addr)
t0=$(date +%s.%N)
$B/skysep-learner --insecure --fleet A --config X --listen 127.0.0.1:0 --coordinator $C --device cpu --threads 1 --checkpoint /tmp/tiny/A.safetensors --checkpoint-every 1 > /dev/null 2> $D/l1a.log & LA=$!
$B/skysep-learner --insecure --fleet B --config Y --listen 127.0.0.1:0 --coordinator $C --device cpu --threads 1 > /dev/null 2> $D/l1b.log &
$B/skysep-actor --insecure --coordinator $C --id a1 --slots 2 2> $D/a1.log &
wait $LA; rc=$?; t1=$(date +%s.%N)
echo "learner A exit code $rc after $(echo "$t1 - $t0" | bc) s"
grep -E "ERROR|training stopped|NOT_SERVING" $D/l1a.log | sed 's/\x1b\[[0-9;]*m//g' | cut -c1-300 | head -4
sleep 30
echo "in the 30 s after: failed episodes $(grep -c 'episode failed' $D/a1.log), coordinator done: $(grep -o 'done=[0-9]*' $D/c1.log | tail -1)"
cleanup

echo "== 2. learner restart (same address, kill -9) under load: failures after it"
camp $D/c2.toml 100000
P=$(python3 -c 'import socket;s=socket.socket();s.bind(("127.0.0.1",0));print(s.getsockname()[1])')
$B/skysep-coordinator --insecure --campaign $D/c2.toml --listen 127.0.0.1:0 --out $D/o2 > $D/c2.addr 2> $D/c2.log &
C=$(addr $D/c2.addr)
$B/skysep-learner --insecure --fleet A --config X --listen 127.0.0.1:$P --coordinator $C --device cpu --threads 1 --checkpoint $D/A2.safetensors --checkpoint-every 5 > /dev/null 2> $D/l2a.log & LA=$!
$B/skysep-learner --insecure --fleet B --config Y --listen 127.0.0.1:0 --coordinator $C --device cpu --threads 1 > /dev/null 2> $D/l2b.log &
$B/skysep-actor --insecure --coordinator $C --id a1 --slots 2 2> $D/a21.log &
$B/skysep-actor --insecure --coordinator $C --id a2 --slots 2 2> $D/a22.log &
sleep 20
f0=$(cat $D/a21.log $D/a22.log | grep -c 'episode failed')
kill -9 $LA; sleep 2
$B/skysep-learner --insecure --fleet A --config X --listen 127.0.0.1:$P --coordinator $C --device cpu --threads 1 --checkpoint $D/A2.safetensors --checkpoint-every 5 > /dev/null 2>> $D/l2a.log &
sleep 20
f1=$(cat $D/a21.log $D/a22.log | grep -c 'episode failed')
echo "failed episodes: $f0 before the kill, $((f1 - f0)) in the 22 s from the kill (2 actors x 2 slots)"
cat $D/a21.log $D/a22.log | grep 'episode failed' | sed 's/\x1b\[[0-9;]*m//g' | sed 's/.*error=//' | cut -c1-90 | sed 's/[0-9]\+/N/g' | sort | uniq -c | sort -rn | head -5
echo "push retries logged: $(cat $D/a21.log $D/a22.log | grep -c 'retrying')"
cleanup

echo "== 3. full disk under the coordinator's journal (64 KiB tmpfs)"
mkdir -p /tmp/tiny2; mountpoint -q /tmp/tiny2 || mount -t tmpfs -o size=64k tmpfs /tmp/tiny2; rm -rf /tmp/tiny2/*
$B/skysep-coordinator --insecure --campaign $D/c1.toml --listen 127.0.0.1:0 --out /tmp/tiny2/o > $D/c3.addr 2> $D/c3.log & CP=$!
C=$(addr $D/c3.addr)
$B/skysep-learner --insecure --fleet A --config X --listen 127.0.0.1:0 --coordinator $C --device cpu --threads 1 > /dev/null 2> $D/l3a.log &
$B/skysep-learner --insecure --fleet B --config Y --listen 127.0.0.1:0 --coordinator $C --device cpu --threads 1 > /dev/null 2> $D/l3b.log &
$B/skysep-actor --insecure --coordinator $C --id a1 --slots 2 2> $D/a3.log &
t0=$(date +%s.%N); wait $CP; rc=$?; t1=$(date +%s.%N)
echo "coordinator exit code $rc after $(echo "$t1 - $t0" | bc) s; records on disk: $(wc -l < /tmp/tiny2/o/episodes.jsonl)"
grep -E "ERROR|journal" $D/c3.log | sed 's/\x1b\[[0-9;]*m//g' | cut -c1-250 | tail -3
cleanup

echo "== 4. a torn journal: the last record cut mid-line, then a restart"
camp $D/c4.toml 60
$B/skysep-coordinator --insecure --campaign $D/c4.toml --listen 127.0.0.1:0 --out $D/o4 > $D/c4.addr 2> $D/c4.log & CP=$!
C=$(addr $D/c4.addr)
$B/skysep-learner --insecure --fleet A --config X --listen 127.0.0.1:0 --coordinator $C --device cpu --threads 1 > /dev/null 2> $D/l4a.log &
$B/skysep-learner --insecure --fleet B --config Y --listen 127.0.0.1:0 --coordinator $C --device cpu --threads 1 > /dev/null 2> $D/l4b.log &
$B/skysep-actor --insecure --coordinator $C --id a1 --slots 2 2> $D/a4.log &
while [ "$(wc -l < $D/o4/episodes.jsonl 2>/dev/null || echo 0)" -lt 30 ]; do sleep 0.2; done
kill -9 $CP; wait $CP 2>/dev/null
n=$(wc -l < $D/o4/episodes.jsonl); sz=$(stat -c %s $D/o4/episodes.jsonl)
truncate -s $((sz - 40)) $D/o4/episodes.jsonl
echo "killed at $n records; cut the last 40 bytes"
$B/skysep-coordinator --insecure --campaign $D/c4.toml --listen ${C#http://} --out $D/o4 > /dev/null 2> $D/c4b.log & CP=$!
wait $CP; echo "restarted coordinator exit $?; records now $(wc -l < $D/o4/episodes.jsonl), distinct indices $(python3 -c "import json;print(len({json.loads(l)['record']['episode'] for l in open('$D/o4/episodes.jsonl')}))")"
grep -iE "cut|torn|resumed" $D/c4b.log | sed 's/\x1b\[[0-9;]*m//g' | cut -c1-250 | head -3
cleanup
