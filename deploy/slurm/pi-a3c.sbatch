#!/usr/bin/env bash
# PI-A3C on a Slurm allocation: the parameter server (and a planner service) on the first node,
# A3C workers and demonstrators as job steps on the others, CURVE keys from a shared directory.
#
#   sbatch --nodes=4 deploy/slurm/pi-a3c.sbatch
#   RESUME=1 RUN_DIR=runs/slurm-1234 sbatch --nodes=4 deploy/slurm/pi-a3c.sbatch   # go on
#
# Settings (environment variables, all optional):
#   PI_A3C_ROOT     the checkout with .venv (default: the directory sbatch was called from)
#   KEYS            key folder on a shared filesystem (default ROOT/keys; made when missing,
#                   with a client pair named "workers" that every worker and `stats` use)
#   RUN_DIR         run directory on a shared filesystem (default ROOT/runs/slurm-JOBID)
#   RESUME          1: continue from RUN_DIR's newest checkpoint
#   DURATION        how long the server runs (e.g. 23h; default: until the job ends)
#   A3C_PER_NODE    A3C worker processes per worker node (default: cores of a step - 1)
#   DEMOS_PER_NODE  demonstrator processes per worker node (default 2)
#   DEMO_NODES      how many of the worker nodes also run demonstrators (default: all)
#   PLANNER_PROCS   planner processes of the service on the first node (default 0: the
#                   demonstrators plan in their own processes)
#   PORT STATS_PORT PLANNER_PORT   5555, 5556, 5557
#   BIND_HOST       the address the server binds (default 0.0.0.0: every interface)
#   EXTRA_TRAIN     more options for the workers (e.g. "--game mini --rollouts 75")
#
#SBATCH --job-name=pi-a3c
#SBATCH --nodes=2
#SBATCH --ntasks-per-node=1
#SBATCH --cpus-per-task=8
#SBATCH --time=24:00:00
#SBATCH --output=pi-a3c-%j.out
set -euo pipefail

ROOT=${PI_A3C_ROOT:-${SLURM_SUBMIT_DIR:-$PWD}}
PI=${PI:-$ROOT/.venv/bin/pi-a3c}
KEYS=${KEYS:-$ROOT/keys}
RUN_DIR=${RUN_DIR:-$ROOT/runs/slurm-${SLURM_JOB_ID:-local}}
PORT=${PORT:-5555}
STATS_PORT=${STATS_PORT:-5556}
PLANNER_PORT=${PLANNER_PORT:-5557}
BIND_HOST=${BIND_HOST:-0.0.0.0}
CPUS=${SLURM_CPUS_PER_TASK:-2}
A3C_PER_NODE=${A3C_PER_NODE:-$(( CPUS > 1 ? CPUS - 1 : 1 ))}
DEMOS_PER_NODE=${DEMOS_PER_NODE:-2}
PLANNER_PROCS=${PLANNER_PROCS:-0}
read -r -a EXTRA <<< "${EXTRA_TRAIN:-}"

mapfile -t NODES < <(scontrol show hostnames "$SLURM_JOB_NODELIST")
if [ "${#NODES[@]}" -lt 2 ]; then
  echo "pi-a3c.sbatch: needs at least 2 nodes (server + workers), got ${#NODES[@]}" >&2
  exit 2
fi
SERVER_NODE=${NODES[0]}
WORKER_NODES=("${NODES[@]:1}")
DEMO_NODES=${DEMO_NODES:-${#WORKER_NODES[@]}}

# Keys: made once, on the shared filesystem every node reads.
[ -f "$KEYS/server.key" ] || "$PI" keys generate "$KEYS" --client workers
KEY_OPTS=(--keys "$KEYS")
WORKER_KEYS=(--keys "$KEYS" --key-name workers)

steps=()
cleanup() { for pid in "${steps[@]}"; do kill "$pid" 2>/dev/null || true; done; wait || true; }
trap cleanup EXIT

SERVER_OPTS=(--bind "tcp://$BIND_HOST:$PORT" --stats-bind "tcp://$BIND_HOST:$STATS_PORT"
             --run-dir "$RUN_DIR" "${KEY_OPTS[@]}")
[ "${RESUME:-0}" = 1 ] && [ -d "$RUN_DIR/checkpoints" ] && SERVER_OPTS+=(--resume "$RUN_DIR")
[ -n "${DURATION:-}" ] && SERVER_OPTS+=(--duration "$DURATION")
rm -f "$RUN_DIR/server.json"
srun --nodes=1 --ntasks=1 --nodelist="$SERVER_NODE" --cpus-per-task=1 \
  "$PI" server "${SERVER_OPTS[@]}" &
server_step=$!

PLANNER_OPTS=()
if [ "$PLANNER_PROCS" -gt 0 ]; then
  srun --nodes=1 --ntasks=1 --nodelist="$SERVER_NODE" --cpus-per-task="$PLANNER_PROCS" \
    --overlap "$PI" planner --bind "tcp://$BIND_HOST:$PLANNER_PORT" --procs "$PLANNER_PROCS" \
    "${KEY_OPTS[@]}" &
  steps+=($!)
  PLANNER_OPTS=(--planner "tcp://$SERVER_NODE:$PLANNER_PORT")
fi

# The workers start once the server has bound (its server.json names the endpoints).
for _ in $(seq 600); do
  [ -f "$RUN_DIR/server.json" ] && break
  kill -0 "$server_step" 2>/dev/null || break  # it exited: no point in waiting
  sleep 0.5
done
[ -f "$RUN_DIR/server.json" ] || { echo "the server did not start; see the job output" >&2; exit 1; }
echo "server on $SERVER_NODE:$PORT (stats :$STATS_PORT), run dir $RUN_DIR"
echo "stats: $PI stats --connect tcp://$SERVER_NODE:$STATS_PORT ${WORKER_KEYS[*]} --watch"

i=0
for node in "${WORKER_NODES[@]}"; do
  srun --nodes=1 --ntasks=1 --nodelist="$node" --cpus-per-task="$A3C_PER_NODE" --overlap \
    "$PI" worker --server "tcp://$SERVER_NODE:$PORT" --role a3c --count "$A3C_PER_NODE" \
    --id "a3c-$node" "${WORKER_KEYS[@]}" "${EXTRA[@]}" &
  steps+=($!)
  if [ "$i" -lt "$DEMO_NODES" ] && [ "$DEMOS_PER_NODE" -gt 0 ]; then
    srun --nodes=1 --ntasks=1 --nodelist="$node" --cpus-per-task="$DEMOS_PER_NODE" --overlap \
      "$PI" worker --server "tcp://$SERVER_NODE:$PORT" --role demonstrator \
      --count "$DEMOS_PER_NODE" --id "demo-$node" "${WORKER_KEYS[@]}" "${PLANNER_OPTS[@]}" \
      "${EXTRA[@]}" &
    steps+=($!)
  fi
  i=$((i + 1))
done

# The job lasts as long as the server: when it stops (--duration, scancel, the time limit),
# the worker steps are stopped too.
wait "$server_step"
