#!/usr/bin/env bash
# The measurements BUILD_NOTES.md lists as open, for one GPU, in priority order. Each job runs
# alone (timings must not share the GPU) under its own time limit, logs to OUT/NAME.log and
# writes its JSON under OUT; a job that fails or runs out of time is noted and the next one runs.
#
#     bash benchmarks/accelerator_jobs.sh [OUT] [JOB ...]     # default OUT: runs/accelerator
#
# With JOB names only those run (in the order below). PyTorch and diffusers must be installed
# beside the project for torch_unet (they are not dependencies).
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

job bench_diffusion 300 python -m experiments.bench diffusion --preset small \
  --json "$OUT/diffusion_small.json"
job torch_unet 120 python -m experiments.torch_unet_bench --preset small \
  --jax-json "$OUT/diffusion_small.json" --json "$OUT/torch_unet_small.json"
job generate_calvin 300 python -m experiments.generate_data --config generate_calvin \
  --out data/calvin --episodes 512 --episodes-per-shard 128 --resume
job pretrain_small 900 python -m experiments.pretrain --config pretrain_small \
  --workdir runs/pretrain_small --overwrite --sampler voxel --loop.max-minutes 13.5 \
  --optimizer.total-steps 18000 --loop.num-steps 18000
job offline_3d 200 python -m experiments.evaluate --suite offline \
  --checkpoint runs/pretrain_small --out "$OUT/offline_3d"
job calvin_expert_1000 300 python -m experiments.evaluate --suite calvin --policy expert \
  --chains 1000 --out "$OUT/calvin_expert_1000"
job infer_voxel 120 python -m experiments.bench infer --preset small --num-beams 1 \
  --sampler voxel --json "$OUT/infer_small_voxel.json"
job train_b128 180 python -m experiments.bench train --batch-size 128 \
  --json "$OUT/train_b128.json"
