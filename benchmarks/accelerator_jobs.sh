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
# command buffers, bench train at batch 128, the 2D-only run on 2,048 episodes with its head
# (14,688 steps). The dataset is not kept between sessions: the pretraining job needs
# generate_calvin in the same session (about 6 minutes on one H200).
set -uo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-runs/accelerator}
shift || true
mkdir -p "$OUT"
WANT=" $* "

. benchmarks/job.sh

# The learning run first: it needs the session's longest stretch. 2,048 episodes (354 s on one
# H200 with generation's threads); a run cut by its limit resumes with the shards it finished.
job generate_calvin 620 python -m experiments.generate_data --config generate_calvin \
  --out data/calvin --episodes 2048 --episodes-per-shard 256 --resume
# The 3D run the same way as the recorded 2D one (benchmarks/learn_h200_2048_head: 14,688
# steps, 6 loader workers, evaluated and saved every 1,500 steps), alone on the GPU: about 8
# minutes at the measured 33.6 steps/s. The configs now hold the voxel sampler, the
# reconstruction head and the task-caption repeats of those runs. The loop stops with a
# TimeoutError if the loader blocks (LoopConfig.data_timeout_s) instead of hanging.
job pretrain_small 1200 python -m experiments.pretrain --config pretrain_small \
  --workdir runs/pretrain_small --overwrite --loader.workers 6 --loop.max-minutes 15 \
  --optimizer.total-steps 14688 --loop.num-steps 14688 --loop.eval-every 1500 \
  --loop.checkpoint-every 1500 --loop.keep 12
job offline_3d 200 python -m experiments.evaluate --suite offline \
  --checkpoint runs/pretrain_small --out "$OUT/offline_3d"
# The recorded tables score 512 held-out samples (77 boxes: one box is 1.3 points of Acc@25);
# 2,048 samples (about 300 boxes) tell 60% apart from the 2D model's 57% more surely.
job offline_3d_2048 400 python -m experiments.evaluate --suite offline \
  --checkpoint runs/pretrain_small --offline.max-samples 2048 --out "$OUT/offline_3d_2048"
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
