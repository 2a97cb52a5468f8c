#!/usr/bin/env bash
# The paper's own settings and each of our departures added to them alone
# (docs/learning.md#the-papers-own-settings-and-what-each-departure-buys): PPOA2C(X)+PPOA2C(Y),
# 2,500 training episodes, the final weights evaluated on 300 held-out episodes.
#
# usage: scripts/ablation.sh [OUT_DIR]     (default runs/ablation; JOBS=2 runs two at a time)
#
# Each run is `skysep train ... --validate-every 0 --threads 1 --seed N --out OUT_DIR/<row>-s<N>`;
# a run whose eval/summary.json exists is skipped, so an interrupted ablation resumes. The
# table is `scripts/seeds.py --rows OUT_DIR/*`. Needs target/release/skysep (./run.sh --help
# builds it).
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-runs/ablation}
jobs=${JOBS:-1}
bin=target/release/skysep
[ -x "$bin" ] || { echo "ablation: $bin is missing; build it with ./run.sh --help" >&2; exit 1; }
ex=docs/experiments

# row name | extra arguments | seeds
rows=(
  "paper||0 1 2 3 4"
  "obs|--scenario $ex/frisco-follower-pending.toml|0 1 2"
  "hyper|--ppo $ex/ppoa2c-best.toml|0 1 2"
  "batches|--ppo $ex/ablation/ppo-batches.toml|0 1 2"
  "progress|--scenario $ex/ablation/frisco-progress1.toml|0 1 2"
  "progress-fair|--scenario $ex/ablation/frisco-progress1.toml --fairness 8|0 1 2"
)

# One line per run, seed-major, so that a short session still has every row on its first seeds.
plan=()
for seed in 0 1 2 3 4; do
  for row in "${rows[@]}"; do
    IFS='|' read -r name extra seeds <<<"$row"
    [[ " $seeds " == *" $seed "* ]] && plan+=("$name|$extra|$seed")
  done
done

run_one() {
  IFS='|' read -r name extra seed <<<"$1"
  dir="$out/$name-s$seed"
  if [ -f "$dir/eval/summary.json" ]; then
    echo "ablation: $dir done already"
    return
  fi
  rm -rf "$dir"
  mkdir -p "$out"
  echo "ablation: $dir: $bin train $extra --seed $seed ($(date -u +%H:%M:%S))"
  start=$(date +%s)
  # shellcheck disable=SC2086 # $extra is a list of arguments
  "$bin" train $extra --validate-every 0 --threads 1 --no-dashboard --seed "$seed" --out "$dir" \
    >"$out/$name-s$seed.log" 2>&1 || { echo "ablation: $dir failed, see $out/$name-s$seed.log" >&2; return 1; }
  echo "ablation: $dir finished in $(($(date +%s) - start)) s"
}

if [ "$jobs" -le 1 ]; then
  for p in "${plan[@]}"; do run_one "$p"; done
else
  export -f run_one
  export out bin
  printf '%s\n' "${plan[@]}" | xargs -d '\n' -P "$jobs" -I{} bash -c 'run_one "$1"' _ {}
fi
echo "ablation: all runs in $out; table: scripts/seeds.py --rows $out/*-s[0-9]"
