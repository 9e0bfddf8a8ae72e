#!/usr/bin/env bash
# Shared body of tools/slurm_train.sh and tools/slurm_test.sh (not meant to be called directly):
#   _slurm_launch.sh SCRIPT PARTITION JOB_NAME NUM_GPUS [ARGS...]
# Outside a job it submits itself with sbatch; inside the job (sbatch runs it again) it starts one task per GPU,
#   srun python tools/SCRIPT --launcher slurm --tcp_port PORT ARGS...
# and, for train.py, requeues the job when the time limit comes near (Slurm sends the batch shell SIGUSR1
# SIGNAL_LEAD_S seconds ahead: forwarded to the tasks, which save a checkpoint and exit with 75) or a task
# exits with 75 (preempted): the requeued job resumes from the run's newest checkpoint.
# Environment: GPUS_PER_NODE (8), CPUS_PER_TASK (5), TIME_LIMIT (sbatch --time; default the partition's),
# SIGNAL_LEAD_S (300), MAX_REQUEUES (20), SBATCH_ARGS, SRUN_ARGS, PYTHON (else .venv/bin/python, else python3),
# LOG_DIR (output/slurm).
set -uo pipefail
script="$1"; shift
name="tools/slurm_${script%.py}.sh"
if [ $# -lt 3 ] || ! [[ "$3" =~ ^[0-9]+$ ]] || [ "$3" -lt 1 ]; then
  echo "usage: bash $name PARTITION JOB_NAME NUM_GPUS --cfg_file CFG [${script} ARGS...]" >&2
  exit 2
fi
partition="$1"; job_name="$2"; gpus="$3"; shift 3
# inside the job this file runs as Slurm's copy of the batch script: the checkout comes through the environment
repo="${MTRK_REPO:-$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)}"
preempted=75  # mtr_kinematic.engine.preemption.PREEMPTED_EXIT_CODE

if [ -z "${MTRK_SLURM_IN_JOB:-}" ]; then  # ------------------------------------------------ submit
  gpus_per_node="${GPUS_PER_NODE:-8}"
  if [ "$gpus" -lt "$gpus_per_node" ]; then gpus_per_node="$gpus"; fi
  nodes=$(( (gpus + gpus_per_node - 1) / gpus_per_node ))
  lead="${SIGNAL_LEAD_S:-300}"
  log_dir="${LOG_DIR:-$repo/output/slurm}"
  mkdir -p "$log_dir"
  args=(--partition="$partition" --job-name="$job_name" --nodes="$nodes" --ntasks="$gpus"
        --ntasks-per-node="$gpus_per_node" --gres="gpu:$gpus_per_node" --cpus-per-task="${CPUS_PER_TASK:-5}"
        --output="$log_dir/%x-%j.log" --open-mode=append --export="ALL,MTRK_SLURM_IN_JOB=1,MTRK_REPO=$repo")
  if [ "$script" = train.py ]; then args+=(--requeue --signal="B:USR1@$lead"); fi
  if [ -n "${TIME_LIMIT:-}" ]; then args+=(--time="$TIME_LIMIT"); fi
  # shellcheck disable=SC2086  # SBATCH_ARGS is a list of extra flags
  exec sbatch "${args[@]}" ${SBATCH_ARGS:-} "$repo/tools/_slurm_launch.sh" "$script" "$partition" "$job_name" "$gpus" "$@"
fi

# ---------------------------------------------------------------------------------------- inside the job
py="${PYTHON:-}"
if [ -z "$py" ]; then
  if [ -x "$repo/.venv/bin/python" ]; then py="$repo/.venv/bin/python"; else py="$(command -v python3 || command -v python)"; fi
fi
port=$(( 10000 + ${SLURM_JOB_ID:-0} % 50000 ))  # the same on every node, different per job
echo "[slurm] job ${SLURM_JOB_ID:-?} ($job_name), restart ${SLURM_RESTART_COUNT:-0}, $gpus task(s), port $port" >&2
requeue=0
step=""
on_usr1() { echo "[slurm] SIGUSR1: the time limit is near; the tasks save a checkpoint and stop" >&2
            requeue=1; kill -USR1 "$step" 2>/dev/null; }
on_term() { echo "[slurm] SIGTERM: the tasks save a checkpoint and stop" >&2; kill -TERM "$step" 2>/dev/null; }
trap on_usr1 USR1
trap on_term TERM
# shellcheck disable=SC2086  # SRUN_ARGS is a list of extra flags
srun --kill-on-bad-exit=1 ${SRUN_ARGS:-} "$py" -u "$repo/tools/$script" --launcher slurm --tcp_port "$port" "$@" &
step=$!
while true; do  # a trapped signal interrupts wait: wait again until the step has ended
  wait "$step"; rc=$?
  if ! kill -0 "$step" 2>/dev/null; then break; fi
done
if [ "$script" = train.py ] && [ "$rc" -ne 0 ] && { [ "$requeue" = 1 ] || [ "$rc" -eq "$preempted" ]; }; then
  if [ "${SLURM_RESTART_COUNT:-0}" -lt "${MAX_REQUEUES:-20}" ]; then
    echo "[slurm] requeueing job $SLURM_JOB_ID: it resumes from the newest checkpoint" >&2
    scontrol requeue "$SLURM_JOB_ID"
  else
    echo "[slurm] not requeued: MAX_REQUEUES=${MAX_REQUEUES:-20} requeues reached" >&2
  fi
fi
exit "$rc"
