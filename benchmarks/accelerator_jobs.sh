#!/usr/bin/env bash
# The measurements BUILD_NOTES.md lists as open, for one GPU, in priority order. Each job runs
# alone (timings must not share the GPU) under its own time limit, logs to OUT/NAME.log and
# writes its JSON under OUT; a job that fails or runs out of time is noted and the next one runs.
#
#     bash benchmarks/accelerator_jobs.sh [OUT] [JOB ...]     # default OUT: runs/accelerator
#
# With JOB names only those run (in the order below). Done and recorded since the script was
# written: bench diffusion, the PyTorch UNet, the 1000-chain expert timing, bench infer voxel,
# the loader workers (17 steps/s with 8), the 1000-chain evaluation with the small model, the
# rewritten flat caster (76k frames/s), bench rollout (20.6k env-steps/s), the RLBench-like
# suite with the small model (212 s), both caster layouts (render only), batch-1 latency with
# command buffers, bench train at batch 128. The dataset is not kept between sessions: the pretraining
# jobs need generate_calvin in the same session (about 8 minutes on one H100).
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

# The learning run first: it needs the session's longest stretch. 2,048 episodes (the 4-minute
# run on them was not over-fitted); a run cut by its limit resumes with the shards it finished.
# Generation now annotates and encodes in 8 threads (its host half was about 80% of a warm
# shard's 42 s on one H100 host).
job generate_calvin 620 python -m experiments.generate_data --config generate_calvin \
  --out data/calvin --episodes 2048 --episodes-per-shard 256 --resume
# The learning run of the backbone issue: at most 15 minutes; size --loop.max-minutes (and the
# schedule's steps, about 25 per second expected now that the loop calls the step over flat
# leaves with batches prefetched) to what the session has left. The config now trains the
# scene reconstruction head (recon_* metrics). metrics.jsonl logs step_ms, input_ms and
# wait_ms; the offline evaluation writes predictions.json (every answer beside its reference:
# read the task captions).
job pretrain_small 1200 python -m experiments.pretrain --config pretrain_small \
  --workdir runs/pretrain_small --overwrite --sampler voxel --loader.workers 12 \
  --loop.max-minutes 15 --optimizer.total-steps 24000 --loop.num-steps 24000 \
  --loop.eval-every 1500 --loop.checkpoint-every 5000
job offline_3d 200 python -m experiments.evaluate --suite offline \
  --checkpoint runs/pretrain_small --out "$OUT/offline_3d"
# The 2D-only switch trained the same way (the issue's comparison on localization), on the same
# dataset (same seed: the same bytes in another session).
job pretrain_small_2d 1200 python -m experiments.pretrain --config pretrain_small_2d \
  --workdir runs/pretrain_small_2d --overwrite --loader.workers 12 \
  --loop.max-minutes 15 --optimizer.total-steps 24000 --loop.num-steps 24000 \
  --loop.eval-every 1500 --loop.checkpoint-every 5000
job offline_2d 200 python -m experiments.evaluate --suite offline \
  --checkpoint runs/pretrain_small_2d --out "$OUT/offline_2d"
# The leading-axis layout rendered 2.07x as fast, but the whole env bench did not finish within
# 150 s with it (the minor axis: about 100 s): which program is slow, compile or run?
# Control with render alone first (the suspect: its program compiled in 48 s with the minor axis).
job env_leading_cr 420 python -m experiments.bench env --batch-sizes 4096 --no-gl \
  --parts control_render --camera-backend flat --flat-geoms-leading \
  --json "$OUT/env_leading_cr_4096.json"
job train_b256 300 python -m experiments.bench train --sampler voxel --batch-size 256 --recon.weight 1 \
  --json "$OUT/train_b256.json"
# The behaviour-cloning baseline rows of both suites (it records and trains on its own demos).
job bc_calvin 420 python -m experiments.evaluate --suite calvin --policy bc --chains 1000 \
  --bc.demos 512 --bc.steps 2000 --out "$OUT/bc_calvin"
job bc_rlbench 420 python -m experiments.evaluate --suite rlbench --policy bc \
  --bc.demos 512 --bc.steps 2000 --out "$OUT/bc_rlbench"
