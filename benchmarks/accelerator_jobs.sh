#!/usr/bin/env bash
# The measurements BUILD_NOTES.md lists as open, for one GPU, in priority order. Each timed job
# runs alone (timings must not share the GPU) under its own time limit, logs to OUT/NAME.log and
# writes its JSON under OUT; a job that fails or runs out of time is noted and the next one runs.
#
#     bash benchmarks/accelerator_jobs.sh [OUT] [JOB ...]     # default OUT: runs/accelerator
#
# With JOB names only those run (in the order below). Done and recorded since the script was
# written: bench diffusion, the PyTorch UNet, the 1000-chain expert timing, bench infer voxel,
# the loader workers (17 steps/s with 8), the 1000-chain evaluation with the small model, the
# rewritten flat caster (76k frames/s), bench rollout (20.6k env-steps/s), the RLBench-like
# suite with the small model (212 s), both caster layouts (render only), batch-1 latency with
# command buffers, bench train at batch 128 and 256 (without the head), the 2D-only run on
# 2,048 episodes with its head (14,688 steps, on the old sim workspace and box bins, so it runs
# again below), the flat caster's leading layout alone (render 150.8k frames/s, control with
# render 44.4k steps/s; now its only layout), bench infer with bfloat16 weights, bench infer with
# the fused decode step (24.5 ms on one H200), bench train at batch 256 with the one-hot
# embedding (with the head and T5 alone), the flat caster's profile. The dataset is not kept
# between sessions: the pretraining jobs need generate_calvin in the same session (about 6
# minutes on one H200).
set -uo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-runs/accelerator}
shift || true
mkdir -p "$OUT"
WANT=" $* "

. benchmarks/job.sh

# Batch-1 action latency with the row-major step kernels and the norms folded into them (98
# kernels per token in a deviceless H100 compile, 196 before): 24.5 ms on one H200 before.
job infer_small 240 python -m experiments.bench infer --preset small --sampler voxel --num-beams 1 \
  --json "$OUT/infer_small.json"
# The flat caster with camera-frame rays and one cap test per capsule, rendering alone at batch
# 4096 (about 90 s with the compile): 159.7k frames/s on one H200 before the change.
job render_4096 200 python -m experiments.bench env --parts render --batch-sizes 4096 --no-gl \
  --camera-backend flat --json "$OUT/render_4096.json"
# The learning runs next: they need the session's longest stretch. 2,048 episodes with the
# fixed sim workspace (354 s on one H200 before it; 1,024 took 254 s on one H100); a run cut by
# its limit resumes with the shards it finished. GEN_EPISODES sets the episodes (default 2048).
# 512 worlds per shard: a warm shard of 128 or 256 worlds took the same 21-26 s (the recording's
# 360 steps are latency-bound at these batches), so fewer, larger shards take less time.
job generate_calvin 620 python -m experiments.generate_data --config generate_calvin \
  --out data/calvin --episodes "${GEN_EPISODES:-2048}" --episodes-per-shard 512 --resume
# The 3D run and the 2D-only one like for like: the same data, 8,000 steps each on the same
# schedule, side by side on the GPU (two processes on one GPU run more steps per second in all
# than one alone: on one H200 two such runs made 22 steps/s each, one alone 33.6). The configs
# hold the voxel sampler, the reconstruction head and the task-caption repeats. The loop stops
# with a TimeoutError if the loader blocks (LoopConfig.data_timeout_s) instead of hanging, and a
# run cut by its job limit saves the step it was on.
# PRETRAIN_MINUTES and PRETRAIN_STEPS fit both runs to the time there is (default 8.5 and 8000).
export XLA_PYTHON_CLIENT_PREALLOCATE=false  # the two runs share the GPU
MINUTES=${PRETRAIN_MINUTES:-8.5}
STEPS=${PRETRAIN_STEPS:-8000}
LIMIT=$(python3 -c "print(int(60 * $MINUTES) + 120)")
for c in pretrain_small pretrain_small_2d; do
  job "$c" "$LIMIT" python -m experiments.pretrain --config "$c" --workdir "runs/$c" \
    --overwrite --loader.workers 6 --loop.max-minutes "$MINUTES" --optimizer.total-steps "$STEPS" \
    --loop.num-steps "$STEPS" --loop.eval-every $((STEPS / 4)) \
    --loop.checkpoint-every $((STEPS / 4)) --loop.keep 4 &
done
wait
# 2,048 held-out samples (about 300 boxes; one box of the 512-sample tables' 77 was 1.3 points
# of Acc@25) tell 60% and a few points between the two models apart; both at once.
job offline_3d_2048 400 python -m experiments.evaluate --suite offline \
  --checkpoint runs/pretrain_small --offline.max-samples 2048 --out "$OUT/offline_3d_2048" &
job offline_2d_2048 400 python -m experiments.evaluate --suite offline \
  --checkpoint runs/pretrain_small_2d --offline.max-samples 2048 --out "$OUT/offline_2d_2048" &
wait
# The whole env table at batch 4096 with the flat caster's geoms on the leading axis (now its
# only layout): alone, control with render compiled in 63 s and rendering 3 s on one H100.
job env_4096 420 python -m experiments.bench env --batch-sizes 4096 --no-gl \
  --camera-backend flat --json "$OUT/env_4096.json"
# The behaviour-cloning baseline rows of both suites (it records and trains on its own demos).
job bc_calvin 420 python -m experiments.evaluate --suite calvin --policy bc --chains 1000 \
  --bc.demos 512 --bc.steps 2000 --out "$OUT/bc_calvin"
job bc_rlbench 420 python -m experiments.evaluate --suite rlbench --policy bc \
  --bc.demos 512 --bc.steps 2000 --out "$OUT/bc_rlbench"
