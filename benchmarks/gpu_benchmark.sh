#!/usr/bin/env bash
# The whole JOPAT benchmark on one CUDA device, in one go (budget: under 8 minutes on an H100).
#
#   bash benchmarks/gpu_benchmark.sh [OUT_DIR]      (default OUT_DIR: $OUT, else benchmarks/results)
#
# Writes OUT_DIR/gpu_sampling.md, OUT_DIR/gpu_training.md and OUT_DIR/gpu_benchmark.md (both
# tables, nvidia-smi, timings of each part). Every part has its own timeout so that one slow
# part cannot eat the budget of the others; a part that times out leaves a note in the table.
# Set COMPILE=1 to also time torch.compile(step) of the sampler (adds ~1-2 min of compilation).
set -u
cd "$(dirname "$0")/.."
OUT_DIR="${1:-${OUT:-benchmarks/results}}"
mkdir -p "$OUT_DIR"
PY="${PYTHON:-python}"
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
REPORT="$OUT_DIR/gpu_benchmark.md"
start=$(date +%s)
{
  echo "# JOPAT GPU benchmark, $(date -Iseconds)"
  echo
  echo '```'
  nvidia-smi --query-gpu=name,memory.total,clocks.max.sm,power.limit,driver_version --format=csv 2>&1
  "$PY" -c "import torch; print('torch', torch.__version__, 'cuda', torch.version.cuda, torch.cuda.get_device_name())" 2>&1
  echo "load average: $(cut -d' ' -f1-3 /proc/loadavg)"
  echo '```'
} > "$REPORT"

EXTRA=()
if [ "${COMPILE:-0}" = "1" ]; then EXTRA=(--compile step); fi

part() {  # part NAME TIMEOUT_S CMD...
  local name=$1 limit=$2; shift 2
  local t0=$(date +%s)
  timeout "$limit" "$@" 2> "$OUT_DIR/$name.log"
  local rc=$?
  echo "$name: rc=$rc, $(( $(date +%s) - t0 )) s" >> "$OUT_DIR/parts.txt"
  if [ $rc -ne 0 ]; then echo "**$name did not finish (rc=$rc, limit ${limit}s); see $name.log**" >> "$REPORT"; fi
}
: > "$OUT_DIR/parts.txt"

# Sampling: reference (UWM-style, diffusers, fp32 eager) vs ours (fp32 eager, bf16, bf16 + CUDA graph).
part sampling 300 "$PY" benchmarks/bench_sampling.py --device cuda --presets tiny paper --batches 1 8 \
  --repeats 20 --warmup 3 --max-seconds 40 --out "$OUT_DIR/gpu_sampling.md" ${EXTRA[@]+"${EXTRA[@]}"} > /dev/null
# Training: fwd + bwd + AdamW in bf16 autocast; data path of the mixed replay buffer.
part training 150 "$PY" benchmarks/bench_training.py --device cuda --presets tiny paper --batch 64 32 \
  --repeats 10 --warmup 3 --max-seconds 40 --out "$OUT_DIR/gpu_training.md" > /dev/null

{
  echo; echo "## Sampling (action-chunk latency)"; echo
  cat "$OUT_DIR/gpu_sampling.md" 2>/dev/null || echo "(no sampling table)"
  echo; echo "## Training"; echo
  cat "$OUT_DIR/gpu_training.md" 2>/dev/null || echo "(no training table)"
  echo; echo "## Parts"; echo; echo '```'; cat "$OUT_DIR/parts.txt"; echo "total: $(( $(date +%s) - start )) s"; echo '```'
} >> "$REPORT"
cat "$REPORT"
