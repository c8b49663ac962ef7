#!/usr/bin/env bash
# The measurements BUILD_NOTES.md lists as open, for one GPU, in priority order. Each job runs
# alone (timings must not share the GPU) under its own time limit, logs to OUT/NAME.log and
# writes its JSON under OUT; a job that fails or runs out of time is noted and the next one runs.
#
#     bash benchmarks/accelerator_jobs.sh [OUT] [JOB ...]     # default OUT: runs/accelerator
#
# With JOB names only those run (in the order below). Done and recorded since the script was
# written: bench diffusion, the PyTorch UNet, the 1000-chain expert timing, bench infer voxel.
set -uo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-runs/accelerator}
shift || true
mkdir -p "$OUT"
WANT=" $* "

job() {  # job NAME SECONDS COMMAND...
  local name=$1 limit=$2
  shift 2
  if [ "$WANT" != "  " ] && [[ "$WANT" != *" $name "* ]]; then return; fi
  echo "== $name (limit ${limit}s): $*" | tee -a "$OUT/jobs.txt"
  local t0=$SECONDS
  timeout --signal=INT --kill-after=20 "$limit" "$@" >"$OUT/$name.log" 2>&1
  echo "== $name: exit $?, $((SECONDS - t0)) s" | tee -a "$OUT/jobs.txt"
}

job generate_calvin 300 python -m experiments.generate_data --config generate_calvin \
  --out data/calvin --episodes 512 --episodes-per-shard 128 --resume
# The pretraining loader alone (batch 32, no goal fields), read threads only vs worker processes.
job loader_threads 120 python -m experiments.bench data --data data/calvin --loader-batches 100 \
  --loader.batch-size 32 --loader.no-goal-fields --json "$OUT/loader_threads.json"
job loader_workers 120 python -m experiments.bench data --data data/calvin --loader-batches 100 \
  --loader.batch-size 32 --loader.no-goal-fields --loader.workers 8 --json "$OUT/loader_workers.json"
# metrics.jsonl logs input_ms and wait_ms: whether the input or the device holds the loop back.
job pretrain_small 900 python -m experiments.pretrain --config pretrain_small \
  --workdir runs/pretrain_small --overwrite --sampler voxel --loader.workers 8 \
  --loop.max-minutes 13.5 --optimizer.total-steps 8000 --loop.num-steps 8000
job offline_3d 200 python -m experiments.evaluate --suite offline \
  --checkpoint runs/pretrain_small --out "$OUT/offline_3d"
# The small model as the policy, timed over the full protocols (it is trained on CALVIN-like
# data only, so the RLBench-like columns measure the engine, not a trained skill).
job calvin_model_1000 420 python -m experiments.evaluate --suite calvin --policy checkpoint \
  --checkpoint runs/pretrain_small --chains 1000 --out "$OUT/calvin_model_1000"
job rlbench_model 420 python -m experiments.evaluate --suite rlbench --policy checkpoint \
  --checkpoint runs/pretrain_small --out "$OUT/rlbench_model"
job train_b128 180 python -m experiments.bench train --batch-size 128 \
  --json "$OUT/train_b128.json"
