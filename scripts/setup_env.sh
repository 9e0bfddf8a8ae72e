#!/usr/bin/env bash
# Create (or reuse) a Python 3.11 virtual environment and install mtr_kinematic from the pinned lock.
#
#   bash scripts/setup_env.sh                 # .venv in the repository root
#   bash scripts/setup_env.sh --venv DIR      # another location
#   bash scripts/setup_env.sh --into-current  # the active interpreter / environment (GPU boxes)
#
# An already-installed torch is never replaced (bring your own CUDA build first); only a missing
# torch is installed, as the lock's CPU build. Re-running is cheap: a finished install is detected.
set -euo pipefail
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="$repo/.venv"
into_current=0
while [ $# -gt 0 ]; do
  case "$1" in
    --venv) venv="$(realpath -m "$2")"; shift 2 ;;
    --into-current) into_current=1; shift ;;
    -h|--help) sed -n '2,9p' "${BASH_SOURCE[0]}"; exit 0 ;;
    *) echo "setup_env.sh: unknown argument '$1' (allowed: --venv DIR, --into-current)" >&2; exit 2 ;;
  esac
done

if [ "$into_current" = 1 ]; then
  py="$(command -v python || command -v python3)"
else
  if [ ! -x "$venv/bin/python" ]; then
    base="$(command -v python3.11 || command -v python3)"
    "$base" -c 'import sys; assert sys.version_info[:2] == (3, 11), sys.version' 2>/dev/null || {
      echo "setup_env.sh: Python 3.11 is required; '$base' is $("$base" --version 2>&1). Install python3.11 and retry." >&2; exit 1; }
    echo "[setup] creating virtual environment $venv"
    "$base" -m venv "$venv"
  fi
  py="$venv/bin/python"
fi
"$py" -c 'import sys; assert sys.version_info[:2] == (3, 11)' || {
  echo "setup_env.sh: $py is not Python 3.11" >&2; exit 1; }

lock="$repo/requirements/lock.txt"
stamp="$("$py" -c 'import sys; print(sys.prefix)')/.mtr_kinematic_lock.sha256"
want="$(sha256sum "$lock" | cut -d' ' -f1)"
if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ] && "$py" -c 'import mtr_kinematic' 2>/dev/null; then
  echo "[setup] environment up to date ($py)"
  exit 0
fi

reqs="$(mktemp)"; trap 'rm -f "$reqs"' EXIT
if "$py" -c 'import torch' 2>/dev/null; then
  echo "[setup] keeping the installed torch $("$py" -c 'import torch; print(torch.__version__)')"
  grep -v -E '^torch==' "$lock" > "$reqs"
else
  cp "$lock" "$reqs"
fi
echo "[setup] installing the pinned lock into $("$py" -c 'import sys; print(sys.prefix)')"
PIP_DISABLE_PIP_VERSION_CHECK=1 "$py" -m pip install -q --no-deps -r "$reqs"
PIP_DISABLE_PIP_VERSION_CHECK=1 "$py" -m pip install -q --no-deps --no-build-isolation -e "$repo"
"$py" -c 'import mtr_kinematic, torch, numpy; print("[setup] ok: mtr_kinematic", mtr_kinematic.__version__, "torch", torch.__version__, "numpy", numpy.__version__)'
echo "$want" > "$stamp"
