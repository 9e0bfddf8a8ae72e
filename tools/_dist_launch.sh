#!/usr/bin/env bash
# Shared body of tools/dist_train.sh and tools/dist_test.sh (not meant to be called directly):
#   _dist_launch.sh SCRIPT NPROC [ARGS...]
# Runs `torchrun --nproc_per_node=NPROC --max-restarts=R SCRIPT --launcher pytorch ARGS...` with a free local port.
# Elastic restarts: when a worker dies, torchrun stops the group and starts it again, up to R times
# (MAX_RESTARTS; default 3 for train.py, whose restarted group resumes from the newest checkpoint, 0 for test.py).
# Multi-node: set NNODES, NODE_RANK, MASTER_ADDR and MASTER_PORT (the same on every node).
# Interpreter: $PYTHON, else the repository's .venv, else python3 on PATH.
set -euo pipefail
script="$1"; shift
if [ $# -lt 1 ] || ! [[ "$1" =~ ^[0-9]+$ ]] || [ "$1" -lt 1 ]; then
  echo "usage: bash tools/dist_${script%.py}.sh NUM_PROCESSES --cfg_file CFG [ARGS...]" >&2
  exit 2
fi
nproc="$1"; shift
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
py="${PYTHON:-}"
if [ -z "$py" ]; then
  if [ -x "$repo/.venv/bin/python" ]; then py="$repo/.venv/bin/python"; else py="$(command -v python3 || command -v python)"; fi
fi
nnodes="${NNODES:-1}"
node_rank="${NODE_RANK:-0}"
addr="${MASTER_ADDR:-127.0.0.1}"
if [ -n "${MASTER_PORT:-}" ]; then
  port="$MASTER_PORT"
else
  port="$("$py" -c 'import socket; s = socket.socket(); s.bind(("", 0)); print(s.getsockname()[1]); s.close()')"
fi
world=$((nproc * nnodes))
if [ "$script" = train.py ]; then restarts="${MAX_RESTARTS:-3}"; else restarts="${MAX_RESTARTS:-0}"; fi
if ! [[ "$restarts" =~ ^[0-9]+$ ]]; then
  echo "tools/dist_${script%.py}.sh: error: MAX_RESTARTS=$restarts must be an integer >= 0" >&2
  exit 2
fi
prev=""
for arg in "$@"; do  # the total batch must split evenly: say so before torchrun starts any process
  if [ "$prev" = "--batch_size" ] && [[ "$arg" =~ ^[0-9]+$ ]] && [ $((arg % world)) -ne 0 ]; then
    echo "tools/dist_${script%.py}.sh: error: --batch_size $arg (the total batch) is not divisible by the $world process(es) of this job; use a multiple of $world" >&2
    exit 2
  fi
  [ "$arg" = "--set" ] && break
  prev="$arg"
done
echo "[dist] $nproc process(es) per node x $nnodes node(s), node rank $node_rank, master $addr:$port," \
  "up to $restarts restart(s) ($py)" >&2
exec "$py" -m torch.distributed.run --nproc_per_node="$nproc" --nnodes="$nnodes" --node_rank="$node_rank" \
  --master_addr="$addr" --master_port="$port" --max-restarts="$restarts" "$repo/tools/$script" --launcher pytorch "$@"
