#!/usr/bin/env bash
# Background training that survives the shell and resumes after the shell is gone.
#
#   scripts/train_background.sh start  RUN_DIR [TRAIN ARGS...]   e.g. --preset cpu_small --data data/train_bop
#   scripts/train_background.sh status RUN_DIR                   alive?, last log rows, summary.json
#   scripts/train_background.sh stop   RUN_DIR                   SIGTERM: checkpoint at the next step, then exit
#   scripts/train_background.sh wait   RUN_DIR                   block until the process ends
#
# `start` always passes --resume, so running it again (after a crash, a reboot or on another day) continues from
# RUN_DIR's newest checkpoint; the train arguments of the first start are remembered in RUN_DIR/train_args and
# reused when none are given.  Output goes to RUN_DIR/stdout.log; metrics to RUN_DIR/log.csv and val.csv; the
# trainer refreshes RUN_DIR/summary.json + loss_curve.png (also: python -m posematcher train-summary RUN_DIR).
# Environment: PYTHON (default: python3), NPROC (> 1: torchrun --nproc-per-node NPROC, DDP over gloo/nccl).
set -euo pipefail

cmd=${1:-}
run=${2:-}
if [[ -z "$cmd" || -z "$run" ]]; then
  sed -n '2,14p' "$0" >&2
  exit 2
fi
shift 2
root=$(cd "$(dirname "$0")/.." && pwd)
py=${PYTHON:-python3}
pidfile="$run/train.pid"

alive() { [[ -f "$pidfile" ]] && kill -0 "$(cat "$pidfile")" 2>/dev/null; }

case "$cmd" in
  start)
    mkdir -p "$run"
    if alive; then echo "already running (pid $(cat "$pidfile"))" >&2; exit 1; fi
    if [[ $# -gt 0 ]]; then printf '%s\n' "$@" > "$run/train_args"; fi
    [[ -f "$run/train_args" ]] || { echo "no train arguments given and none saved in $run/train_args" >&2; exit 2; }
    mapfile -t args < "$run/train_args"
    if [[ "${NPROC:-1}" -gt 1 ]]; then
      launch=("$py" -m torch.distributed.run --standalone --nproc-per-node "$NPROC" -m posematcher)
    else
      launch=("$py" -m posematcher)
    fi
    echo "=== $(date -Is) start: ${launch[*]} train ${args[*]} --out $run --resume" >> "$run/stdout.log"
    PYTHONPATH="$root${PYTHONPATH:+:$PYTHONPATH}" setsid nohup "${launch[@]}" train "${args[@]}" --out "$run" \
      --resume --no-progress >> "$run/stdout.log" 2>&1 < /dev/null &
    echo $! > "$pidfile"
    echo "started pid $! (log: $run/stdout.log)"
    ;;
  status)
    if alive; then echo "running (pid $(cat "$pidfile"))"; else echo "not running"; fi
    [[ -f "$run/log.csv" ]] && { head -n 1 "$run/log.csv"; tail -n 3 "$run/log.csv"; }
    [[ -f "$run/summary.json" ]] && cat "$run/summary.json"
    ;;
  stop)
    if alive; then kill -TERM "$(cat "$pidfile")"; echo "sent SIGTERM to $(cat "$pidfile")"; else echo "not running"; fi
    ;;
  wait)
    while alive; do sleep 5; done
    tail -n 2 "$run/stdout.log" 2>/dev/null || true
    ;;
  *)
    echo "unknown command $cmd (start|status|stop|wait)" >&2
    exit 2
    ;;
esac
