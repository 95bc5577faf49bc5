#!/usr/bin/env bash
# SB3 PPO against the project's A3C and PI-A3C on mini against Static (issue 22):
#   bash experiments/sb3-vs-a3c-static.sh runs/sb3-vs-a3c            # the full comparison
#   DURATION=1m SEEDS=1 bash experiments/sb3-vs-a3c-static.sh runs/sb3-short
#   SB3_THREADS=2 SB3_VEC=dummy bash ...   # PPO's torch threads and SB3 vector env
#                                          # (default 1 and dummy; benchmarks/bench_sb3.py)
# First the spec's A3C and PI-A3C runs (`pi-a3c experiment`, resumable), then one PPO run
# per seed into OUT/sb3-ppo/seed-S with the same training time, evaluation period, games
# and seeds (a finished one is skipped; an unfinished one is started over, as PPO keeps no
# checkpoint here), then the summary of all three variants. The machine should be left to
# it: every run is timed by the wall clock.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:?usage: sb3-vs-a3c-static.sh OUT_DIR}
DURATION=${DURATION:-15m}
SEEDS=${SEEDS:-1,2,3}
EVAL_EVERY=${EVAL_EVERY:-2m}
EVAL_GAMES=${EVAL_GAMES:-30}
PI_A3C=${PI_A3C:-.venv/bin/pi-a3c}
SB3_THREADS=${SB3_THREADS:-1}
SB3_VEC=${SB3_VEC:-dummy}
"$PI_A3C" experiment experiments/sb3-vs-a3c-static.toml --out "$OUT" --resume \
  --duration "$DURATION" --seeds "$SEEDS" --eval-every "$EVAL_EVERY" \
  --eval-games "$EVAL_GAMES" --no-progress
for seed in ${SEEDS//,/ }; do
  run="$OUT/sb3-ppo/seed-$seed"
  if [ -f "$run/FINISHED" ]; then
    echo "sb3-ppo/seed-$seed: finished already" >&2
    continue
  fi
  rm -rf "$run"
  "$PI_A3C" sb3 --out "$run" --seed "$seed" --game mini --opponent static \
    --duration "$DURATION" --eval-every "$EVAL_EVERY" --eval-games "$EVAL_GAMES" \
    --eval-layouts stratified --threads "$SB3_THREADS" --vec "$SB3_VEC" \
    2> >(tee -a "$OUT/sb3-ppo-seed-$seed.log" >&2)
done
"$PI_A3C" summarize "$OUT"
