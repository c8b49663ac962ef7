#!/usr/bin/env bash
# The measurements BUILD_NOTES.md lists as open, for one GPU, in priority order. Each job runs
# alone (timings must not share the GPU) under its own time limit, logs to OUT/NAME.log and
# writes its JSON under OUT; a job that fails or runs out of time is noted and the next one runs.
#
#     bash benchmarks/accelerator_jobs.sh [OUT] [JOB ...]     # default OUT: runs/accelerator
#
# With JOB names only those run (in the order below). Done and recorded since the script was
# written: bench diffusion, the PyTorch UNet, the 1000-chain expert timing, bench infer voxel,
# the loader workers (17 steps/s with 8), the 1000-chain evaluation with the small model.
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

# The rewritten flat caster (one reduction over geoms per type) against the tiled fused caster.
job render_flat 240 python -m experiments.bench env --batch-sizes 1024 4096 --parts render \
  --no-gl --camera-backend flat --json "$OUT/render_flat.json"
job render_fused 240 python -m experiments.bench env --batch-sizes 4096 --parts render \
  --no-gl --camera-backend fused --json "$OUT/render_fused.json"
# The rollout engine's env-steps/s: 1000 CALVIN-like chains of the scripted expert, the
# protocol's budgets, rendering both views every step (the expert re-plans every step).
job rollout_expert 420 python -m experiments.bench rollout --batch-sizes 1000 --length 5 \
  --steps 360 --repeats 1 --json "$OUT/rollout_expert.json"
# 512 episodes were over-fitted within 2k steps (held-out loss rising after): four times as many.
# A run cut by its limit resumes with the shards it finished.
job generate_calvin 900 python -m experiments.generate_data --config generate_calvin \
  --out data/calvin --episodes 2048 --episodes-per-shard 256 --resume
# metrics.jsonl logs step_ms, input_ms and wait_ms: what holds the loop back.
job pretrain_small 900 python -m experiments.pretrain --config pretrain_small \
  --workdir runs/pretrain_small --overwrite --sampler voxel --loader.workers 8 \
  --loop.max-minutes 10 --optimizer.total-steps 10000 --loop.num-steps 10000
job offline_3d 200 python -m experiments.evaluate --suite offline \
  --checkpoint runs/pretrain_small --out "$OUT/offline_3d"
# The small model as the policy over the RLBench-like suite (it is trained on CALVIN-like data
# only, so the columns measure the engine's time, not a trained skill).
job rlbench_model 420 python -m experiments.evaluate --suite rlbench --policy checkpoint \
  --checkpoint runs/pretrain_small --out "$OUT/rlbench_model"
job train_b128 180 python -m experiments.bench train --batch-size 128 \
  --json "$OUT/train_b128.json"
