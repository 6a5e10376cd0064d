#!/usr/bin/env bash
# A short GPU smoke job for a machine with a CUDA GPU (about 5-10 minutes on one GPU):
#   1. a state agent (ecl on chemical-chain) and a pixel agent (ifactor on cartpole-distractor) at
#      the tiny preset for a few hundred env steps each, killed (SIGKILL) after their first
#      checkpoint and resumed from it to the end, with torch.cuda.set_sync_debug_mode("warn"): every
#      call site that makes the host wait for the GPU is warned about once, and listed at the end;
#   2. the pixel agent for a few steps at train.precision=bf16 (or fp16 where the GPU lacks bf16);
#   3. scripts/bench.py --sections update_s on the GPU (seconds per update of dreamer, ifactor, ecl).
#
#   scripts/gpu_check.sh [OUT]        (default OUT: runs/gpu_check; replaced on each call)
#
# Exit status: 0 when every step ran, 77 on a machine without a CUDA device (nothing checked),
# otherwise the failing step's. PY names the interpreter (default .venv/bin/python).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
OUT=${1:-runs/gpu_check}
export MUJOCO_GL=${MUJOCO_GL:-egl}

if ! "$PY" -c "import sys, torch; sys.exit(0 if torch.cuda.is_available() else 1)"; then
    echo "[gpu_check] no CUDA device on this machine: nothing checked" >&2
    exit 77
fi
rm -rf "$OUT"
mkdir -p "$OUT"
"$PY" -c "import torch; p = torch.cuda.get_device_properties(0); print(f'[gpu_check] {p.name}, \
{p.total_memory / 2**30:.0f} GiB, torch {torch.__version__}, CUDA {torch.version.cuda}')" | tee "$OUT/device.txt"

# `latent-ecl train` with the sync debug mode on (it has to be set in the training process itself)
TRAIN=("$PY" -c "import sys, torch; torch.cuda.set_sync_debug_mode('warn'); sys.argv[0] = 'latent-ecl train'
from latent_ecl_cli.main import main; main(['train', *sys.argv[1:]])")

# run NAME ARGS...: train until the first checkpoint, SIGKILL, then rerun the same command (a resume)
kill_and_resume() {
    local name=$1
    shift
    local dir="$OUT/$name"
    echo "[gpu_check] $name: training until its first checkpoint, then SIGKILL" >&2
    "${TRAIN[@]}" --logdir "$dir" --quiet "$@" > "$OUT/$name.log" 2>&1 &
    local pid=$!  # the training process itself: SIGKILL leaves it no time to save
    while [ ! -f "$dir/ckpt/latest.pt" ]; do
        if ! kill -0 "$pid" 2> /dev/null; then
            echo "[gpu_check] $name ended before its first checkpoint: see $OUT/$name.log" >&2
            tail -20 "$OUT/$name.log" >&2
            return 1
        fi
        sleep 1
    done
    sleep 2  # a little past the checkpoint
    kill -9 "$pid" 2> /dev/null || true
    wait "$pid" 2> /dev/null || true
    echo "[gpu_check] $name: killed; resuming" >&2
    "${TRAIN[@]}" --logdir "$dir" --quiet "$@" >> "$OUT/$name.log" 2>&1
    grep -q '"resumes": [1-9]' <("$PY" -c "import torch, json, sys
print(json.dumps(torch.load(sys.argv[1], weights_only=True)['counters']))" "$dir/ckpt/latest.pt") \
        || { echo "[gpu_check] $name: the second run did not resume" >&2; return 1; }
    echo "[gpu_check] $name: resumed and finished" >&2
}

kill_and_resume state --env chemical-chain --agent ecl --preset tiny  # 3000 env steps, a checkpoint each 1000
kill_and_resume pixel --env cartpole-distractor --agent ifactor --preset tiny --steps 1200 ckpt_every=600 \
    train.prefill=300 train.pretrain=20
low=$("$PY" -c "import torch; print('bf16' if torch.cuda.is_bf16_supported() else 'fp16')")
echo "[gpu_check] pixel at train.precision=$low" >&2
"${TRAIN[@]}" --logdir "$OUT/pixel-$low" --quiet --env cartpole-distractor --agent ecl --preset tiny --steps 600 \
    train.prefill=300 train.pretrain=20 "train.precision=$low" > "$OUT/pixel-$low.log" 2>&1 \
    || { tail -20 "$OUT/pixel-$low.log" >&2; exit 1; }

echo "[gpu_check] scripts/bench.py --sections update_s" >&2
"$PY" scripts/bench.py --sections update_s --out "$OUT/bench.json" > /dev/null 2> "$OUT/bench.log" \
    || { tail -20 "$OUT/bench.log" >&2; exit 1; }
"$PY" -c "import json, sys; u = json.load(open(sys.argv[1]))['update_s']
print('[gpu_check] seconds per update on', u['device'] + ':', ', '.join(f'{k} {u[k]:.4f}' for k in
      ('dreamer', 'ifactor', 'ecl', 'ecl_step2')))" "$OUT/bench.json"

echo "[gpu_check] host syncs warned about (each call site once per process):"
for log in "$OUT"/state.log "$OUT"/pixel.log "$OUT/pixel-$low.log"; do
    sites=$(grep "synchronizing CUDA operation" "$log" | grep -oE '^\S+\.py:[0-9]+' | sort | uniq -c \
            | sort -rn || true)
    echo "  $(basename "$log" .log): $(printf '%s' "$sites" | grep -c . || true) call sites"
    [ -n "$sites" ] && printf '%s\n' "$sites" | sed 's/^/    /'
done
echo "[gpu_check] done: $OUT"
