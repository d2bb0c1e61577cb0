#!/usr/bin/env bash
# GPU figures of idol-rl, in about 5 minutes on one GPU (issue 16 item 4):
#   1. PDMScorer proposals/s at K = 256 and K = 8,192 anchors on CUDA, and on 1 CPU thread in the
#      same run (the ratio);
#   2. a navtrain-sized metric cache (100k scenes x 8,192 anchors) extrapolated from those rates;
#   3. idol_paper batch-1 FPS (float32 and bf16 autocast; the paper: 17.65 FPS on an RTX 3090),
#      batch-8 throughput and training samples/s (benchmarks/bench_planner.py --device);
#   4. the fine-tuning loop's throughput with the learner on CUDA (benchmarks/bench_training.py
#      --device) on a generated 16-scene dataset (generated and rendered on the CPU).
# Every figure is printed as it is measured, then a summary; the JSON of each step stays in $OUT.
# Without a CUDA device it measures nothing and exits with status 3 and a message saying so.
#
#   benchmarks/gpu.sh                      # DEVICE=cuda:1 PYTHON=... OUT=... to change the defaults
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
PY="${PYTHON:-$ROOT/.venv/bin/python}"
[ -x "$PY" ] || PY="$(command -v python3)"
DEVICE="${DEVICE:-cuda}"
OUT="${OUT:-$(mktemp -d "${TMPDIR:-/tmp}/idol_rl_gpu.XXXXXX")}"
STEP_LIMIT="${STEP_LIMIT:-150}"   # seconds per step before it is cut (the whole script stays near 5 minutes)
export PYTHONPATH="$ROOT${PYTHONPATH:+:$PYTHONPATH}" OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}" WANDB_MODE=disabled
mkdir -p "$OUT"
cd "$ROOT"

"$PY" - "$DEVICE" <<'EOF' || exit 3
import sys
import torch
from idol_rl.device import resolve_device
if not torch.cuda.is_available():
    sys.exit(f"gpu.sh: torch {torch.__version__} (CUDA build {torch.version.cuda}) sees no CUDA device: nothing measured "
             "(run it where a GPU is lent; the CPU figures come from benchmarks/bench_*.py)")
try:
    device = resolve_device(sys.argv[1], key="DEVICE")
except ValueError as err:
    sys.exit(f"gpu.sh: {err}")
if device.type != "cuda":
    sys.exit(f"gpu.sh: DEVICE={sys.argv[1]} is not a CUDA device: nothing measured")
print(f"gpu.sh: {torch.cuda.get_device_name(device)} ({device}), torch {torch.__version__}, CUDA {torch.version.cuda}")
EOF

start=$SECONDS
last_json() { tail -n 1 "$1"; }
run() {  # run NAME CMD...: CMD's output shown and kept in $OUT/NAME.log, its last line (JSON) in $OUT/NAME.json
    local name=$1; shift
    echo "== $name: $*"
    if ! timeout "$STEP_LIMIT" "$@" 2>&1 | tee "$OUT/$name.log"; then
        echo "gpu.sh: step '$name' failed or ran past ${STEP_LIMIT} s (log: $OUT/$name.log)" >&2
        exit 1
    fi
    last_json "$OUT/$name.log" > "$OUT/$name.json"
}

# 1. the scorer: CUDA, then one CPU thread (fewer scenes at K = 8,192: the rate is per proposal)
run scorer_cuda_k256  "$PY" benchmarks/bench_scorer.py --device "$DEVICE" --scenes 8 --anchors 256 --repeats 3 --reference 0
run scorer_cuda_k8192 "$PY" benchmarks/bench_scorer.py --device "$DEVICE" --scenes 8 --anchors 8192 --repeats 2 --reference 0
run scorer_cpu_k256   "$PY" benchmarks/bench_scorer.py --device cpu --threads 1 --scenes 8 --anchors 256 --repeats 2 --reference 0
run scorer_cpu_k8192  "$PY" benchmarks/bench_scorer.py --device cpu --threads 1 --scenes 1 --anchors 8192 --repeats 1 --reference 0

# 3. the planner: idol_paper on the GPU only
run planner "$PY" benchmarks/bench_planner.py --device "$DEVICE" --repeats 10 --warmup 3 --train-batch 4

# 4. the fine-tuning loop, learner on the GPU (collector and scorer on the CPU, as in idol-rl finetune)
"$PY" - "$OUT/train_data" <<'EOF'
import sys
from pathlib import Path
from idol_rl.sensors import build_feature_cache
from idol_rl.trainers.common import small_sensor_config
from idol_rl.worlds.highway import generate_dataset
out = Path(sys.argv[1])
if not (out / "manifest.json").is_file():  # in this process (workers=1): a script read from stdin cannot be re-imported by spawned workers
    generate_dataset(out, 16, seed=0, workers=1, progress=False)
    build_feature_cache(out, small_sensor_config(), workers=1, progress=False)
print(f"gpu.sh: 16-scene dataset with idol_small features in {out}")
EOF
run training "$PY" benchmarks/bench_training.py --dataset "$OUT/train_data" --device "$DEVICE" --steps 10 --batch 8 \
    --workers 0 --dry-scenes 0

# the summary, with 2. the navtrain extrapolation (benchmarks/gpu_summary.py)
"$PY" benchmarks/gpu_summary.py "$OUT" $((SECONDS - start))
