#!/usr/bin/env bash
# Retrain the shipped regressor for the wide pose / camera distribution (issue 14, item 2).
#
# A fine-tune from the shipped weights on today's training split plus a wide one, run in bounded
# sessions that checkpoint and resume. The exact commands (what `data` and `run` execute):
#
#   everybody --threads 1 synth /work/data/train      --split train --n 8000 --seed 0               # README's split
#   everybody --threads 1 synth /work/data/train-wide --split train --n 8000 --seed 10 --poses wide
#   everybody --threads 1 train --data /work/data/train,/work/data/train-wide --out /work/data/wide.pt \
#       --init default --lr 3e-4 --epochs 40 --max-steps 10000 --seed 3
#
# 16000 items, batch 64 (default) -> 250 steps / epoch; 10000 steps = 40 epochs (the shipped model saw
# about 39 epochs of 8000 items in its two stages); Adam 3e-4 (stage 2's lr), 100 warm-up steps, cosine
# decay to 0.05 x over the 10000 steps. Checkpoints every 200 steps and
# at each epoch end (atomic writes; with optimizer state, step, history and summed wall time).
#
# Resume: rerunning the same train command resumes from --out (the CLI's --resume is on by default;
# --init is then ignored; batch order and augmentation are a function of seed and step, so a resumed
# run follows the same schedule). No --time-limit on purpose: in the trainer it is a TOTAL over all
# resumes (the checkpoint's wall_s counts) and it also drives the cosine schedule (lr follows the
# larger of the step and the time fraction), so a per-invocation value would end the run after one
# session, or bend the schedule at every session's end. A session is bounded instead from outside:
# after SESSION_S seconds (or when $STOP_FILE appears), this script waits for the next checkpoint
# to be written and only then sends SIGTERM to the trainer, so at most a step or two is lost.
#
# Usage (from the repository root):
#   benchmarks/retrain_wide.sh start    # background (nohup): data if missing, then one training session
#   benchmarks/retrain_wide.sh status   # running?, step / total, last logged losses
#   benchmarks/retrain_wide.sh stop     # stop after the next checkpoint (touches $STOP_FILE)
#   benchmarks/retrain_wide.sh run      # the same as start, in the foreground
#   benchmarks/retrain_wide.sh data     # only the two training splits (synth resumes partial ones)
# Environment: SESSION_S (default 14400 s = 4 h; 0 = no limit), DATA (default /work/data), MAX_STEPS
# (default 10000; session 7 resumed the step-2250 checkpoint with MAX_STEPS=7000 to finish in one session).
# Progress is also in the checkpoint's history (one record per 20 steps): `status` prints the last.
# Then: OMP_NUM_THREADS=1 .venv/bin/python benchmarks/eval_regressor_wide.py --checkpoint wide=$DATA/wide.pt \
#         --out 'benchmarks/results/regressor-wide-{step}.json'   (validation seeds only)
set -euo pipefail

REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$REPO"
DATA="${DATA:-/work/data}"
CKPT="$DATA/wide.pt"
LOG="$DATA/retrain_wide.log"
PIDFILE="$DATA/retrain_wide.pid"          # the driver (session) process
TRAIN_PIDFILE="$DATA/retrain_wide.train.pid"
STOP_FILE="$DATA/wide.stop"
SESSION_S="${SESSION_S:-14400}"
MAX_STEPS="${MAX_STEPS:-10000}"       # total steps; a resume may shorten it (the cosine then ends there)
TRAIN_N="${TRAIN_N:-8000}"             # items per training split (only for testing this script)
export ANNY_CACHE_DIR="${ANNY_CACHE_DIR:-$HOME/.cache/anny}"
export EVERYBODY_CACHE="${EVERYBODY_CACHE:-$HOME/.cache/everybody}"
export OMP_NUM_THREADS=1 OMP_WAIT_POLICY=PASSIVE MKL_NUM_THREADS=1 EVERYBODY_THREADS=1
EB=("$REPO/.venv/bin/everybody" --threads 1)
PY="$REPO/.venv/bin/python"
TRAIN_ARGS=(train --data "$DATA/train,$DATA/train-wide" --out "$CKPT" --init default
            --lr 3e-4 --epochs 40 --max-steps "$MAX_STEPS" --seed 3)

ts() { date -u +%FT%TZ; }

n_items() {  # items written to a synth dataset (0 if none)
  "$PY" - "$1" <<'EOF'
import json, sys
from pathlib import Path
p = Path(sys.argv[1]) / "annotations.json"
try:
    print(len(json.loads(p.read_text())["images"]))
except Exception:
    print(0)
EOF
}

data() {
  if [ "$(n_items "$DATA/train")" -lt "$TRAIN_N" ]; then
    "${EB[@]}" synth "$DATA/train" --split train --n "$TRAIN_N" --seed 0 > "$DATA/synth-train.json"
  fi
  if [ "$(n_items "$DATA/train-wide")" -lt "$TRAIN_N" ]; then
    "${EB[@]}" synth "$DATA/train-wide" --split train --n "$TRAIN_N" --seed 10 --poses wide > "$DATA/synth-train-wide.json"
  fi
}

status() {
  if [ -f "$PIDFILE" ] && [ "$(cat "$PIDFILE")" != "$$" ] && kill -0 "$(cat "$PIDFILE")" 2>/dev/null; then
    echo "driver running (pid $(cat "$PIDFILE"))"
  else
    echo "driver not running"
  fi
  if [ -f "$TRAIN_PIDFILE" ] && kill -0 "$(cat "$TRAIN_PIDFILE")" 2>/dev/null; then
    echo "trainer running (pid $(cat "$TRAIN_PIDFILE"))"
  fi
  [ -f "$CKPT" ] || { echo "no checkpoint yet ($CKPT)"; return 0; }
  "$PY" - "$CKPT" <<'EOF'
import os, sys, time, torch
p = sys.argv[1]
c = torch.load(p, map_location="cpu", weights_only=True)
h = c.get("history") or [{}]
last = h[-1]
print(f"checkpoint {p}: step {c['step']}/{c.get('total_steps')} epoch {c['epoch']} "
      f"wall {c.get('wall_s', 0) / 3600:.2f} h, written {time.strftime('%H:%M:%S UTC', time.gmtime(os.path.getmtime(p)))}")
keys = ("total", "kp2d", "joints3d", "vertices", "rest_vertices", "pose", "shape", "cam")
print("last logged (mean of 20 steps): step", last.get("step"), "lr %.2e" % last.get("lr", 0),
      " ".join(f"{k} {last[k]:.4f}" for k in keys if k in last))
if len(h) >= 10:
    import numpy as np
    w = min(50, len(h) // 2)
    a = np.mean([r["total"] for r in h[:w]]); b = np.mean([r["total"] for r in h[-w:]])
    print(f"total loss: first {w} logs {a:.4f} -> last {w} logs {b:.4f}")
EOF
}

mtime() { stat -c %Y "$CKPT" 2>/dev/null || echo 0; }

run() {
  echo "[$(ts)] session start (SESSION_S=$SESSION_S)"
  data
  rm -f "$STOP_FILE"
  echo "[$(ts)] + everybody --threads 1 ${TRAIN_ARGS[*]}"
  "${EB[@]}" "${TRAIN_ARGS[@]}" &
  local pid=$! t0=$SECONDS last_status=$SECONDS
  echo "$pid" > "$TRAIN_PIDFILE"
  while kill -0 "$pid" 2>/dev/null; do
    sleep 15
    if [ $((SECONDS - last_status)) -ge 900 ]; then
      echo; echo "[$(ts)] $(status 2>&1 | grep -E '^(checkpoint|last)' | tr '\n' ' ')"; last_status=$SECONDS
    fi
    local why=""
    if [ "$SESSION_S" -gt 0 ] && [ $((SECONDS - t0)) -ge "$SESSION_S" ]; then why="session limit ($SESSION_S s)"; fi
    if [ -f "$STOP_FILE" ]; then why="stop file $STOP_FILE ($(stat -c '%y' "$STOP_FILE"))"; fi
    if [ -n "$why" ]; then
      echo; echo "[$(ts)] $why after $((SECONDS - t0)) s: waiting for the next checkpoint, then SIGTERM"
      local m0; m0=$(mtime)
      while kill -0 "$pid" 2>/dev/null && [ "$(mtime)" = "$m0" ]; do sleep 2; done
      sleep 1
      kill -TERM "$pid" 2>/dev/null || true
      break
    fi
  done
  wait "$pid" || true
  rm -f "$TRAIN_PIDFILE" "$STOP_FILE"
  echo; echo "[$(ts)] session end"; status
  echo "resume: benchmarks/retrain_wide.sh start"
}

case "${1:-}" in
  start)
    if [ -f "$PIDFILE" ] && kill -0 "$(cat "$PIDFILE")" 2>/dev/null; then
      echo "already running (pid $(cat "$PIDFILE")); log: $LOG"; exit 1
    fi
    mkdir -p "$DATA"
    nohup "$0" run >> "$LOG" 2>&1 < /dev/null &
    echo $! > "$PIDFILE"
    echo "started (pid $!); log: $LOG; checkpoint: $CKPT"
    ;;
  run) run ;;
  data) data ;;
  status) status ;;
  stop) touch "$STOP_FILE"; echo "will stop after the next checkpoint" ;;
  *) sed -n '2,36p' "$0"; exit 2 ;;
esac
