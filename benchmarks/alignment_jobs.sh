#!/usr/bin/env bash
# The alignment stage's GPU results (the world-model issue) in one session of about 30 minutes
# on one H100 or H200: a dataset, then the LLM and the three diffusion stages sharing the GPU,
# then the alignment run and its text-conditioning ablation sharing it, then the world-model
# loop and the closed loop with and without the imagined goal. Stages are cut to fit: the
# numbers are a first GPU table, not converged models.
#
#     bash benchmarks/alignment_jobs.sh [OUT]      # default OUT: runs/alignment
#
# GPU work per stage, alone, from the recorded benchmarks: LLM 7,000 steps at ~33 steps/s
# (3.5 min), autoencoder 1,500 steps at 80 ms (2 min), RGB-D goal model 2,500 at 59 ms (2.5
# min), point goal model 1,500 at 140 ms (3.5 min); shared, the phase takes about their sum.
# Each job logs to OUT/NAME.log and notes its exit status and seconds in OUT/jobs.txt.
set -uo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-runs/alignment}
mkdir -p "$OUT"

. benchmarks/job.sh
export XLA_PYTHON_CLIENT_PREALLOCATE=false  # several processes share the GPU

job generate_calvin 420 python -m experiments.generate_data --config generate_calvin \
  --out data/calvin --episodes 1024 --episodes-per-shard 256 --resume

# Phase 1: the four source runs at once (each in its own process).
job pretrain_small 900 python -m experiments.pretrain --config pretrain_small \
  --workdir runs/pretrain_small --overwrite --loader.workers 4 --loop.max-minutes 12 \
  --optimizer.total-steps 7000 --loop.num-steps 7000 --loop.eval-every 3500 \
  --loop.checkpoint-every 3500 &
(
  job diffusion_vae 420 python -m experiments.train_diffusion --config diffusion_vae_small \
    --overwrite --optimizer.total-steps 1500 --loop.num-steps 1500 --loop.eval-every 1500 \
    --loop.checkpoint-every 1500
  job diffusion_rgbd 600 python -m experiments.train_diffusion --config diffusion_rgbd_small \
    --overwrite --optimizer.total-steps 2500 --loop.num-steps 2500 --loop.eval-every 2500 \
    --loop.checkpoint-every 2500
) &
job diffusion_point 900 python -m experiments.train_diffusion --config diffusion_point_small \
  --overwrite --optimizer.total-steps 1500 --loop.num-steps 1500 --loop.eval-every 1500 \
  --loop.checkpoint-every 1500 &
wait

# Phase 2: the alignment run and the "Instruct-P2P* / Point-E*" ablation (diffusion on its own
# text conditioning) at once.
job align_small 600 python -m experiments.align --config align_small --overwrite \
  --optimizer.total-steps 1000 --loop.num-steps 1000 --loop.eval-every 1000 \
  --loop.checkpoint-every 1000 &
job align_text 600 python -m experiments.align --config align_small --condition text \
  --workdir runs/align_small_text --overwrite --optimizer.total-steps 1000 \
  --loop.num-steps 1000 --loop.eval-every 1000 --loop.checkpoint-every 1000 &
wait

# Phase 3: the goal and localisation tables of both, then the closed loop with and without the
# imagined goal (64 chains: the world model samples both goals at every call).
job world_model 300 python -m experiments.world_model --checkpoint runs/align_small \
  --out "$OUT/world_model" --overwrite
job world_model_text 300 python -m experiments.world_model --checkpoint runs/align_small_text \
  --out "$OUT/world_model_text" --overwrite
job calvin_imagined 420 python -m experiments.evaluate --suite calvin --policy world_model \
  --checkpoint runs/align_small --chains 64 --out "$OUT/calvin_imagined" --overwrite
job calvin_no_goal 420 python -m experiments.evaluate --suite calvin --policy world_model \
  --checkpoint runs/align_small --chains 64 --no-imagine-goal --out "$OUT/calvin_no_goal" \
  --overwrite
