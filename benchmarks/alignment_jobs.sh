#!/usr/bin/env bash
# The alignment stage's GPU results (the world-model issue) in one session of about 20 minutes
# on one H100 or H200: a CALVIN-like and an RLBench-like dataset (one tokenizer), then the LLM,
# its 2D baseline and the three diffusion stages on both, sharing the GPU; then the alignment
# run, its text-conditioning ablation and the LLMs' offline evaluations; then the goal tables and
# the closed loops of both suites with and without the imagined goal, all at once. Training
# stages stop at a time limit (`--loop.max-minutes`, counted after the first compiled step; the
# last step is evaluated and saved): the numbers are a first GPU table, not converged models.
#
#     bash benchmarks/alignment_jobs.sh [OUT]      # default OUT: runs/alignment
#
# Each job logs to OUT/NAME.log and notes its exit status and seconds in OUT/jobs.txt.
set -uo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-runs/alignment}
mkdir -p "$OUT"

. benchmarks/job.sh
export XLA_PYTHON_CLIENT_PREALLOCATE=false  # several processes share the GPU

job generate_calvin 420 python -m experiments.generate_data --config generate_calvin \
  --out data/calvin --episodes 1024 --episodes-per-shard 256 --resume
job generate_rlbench 360 python -m experiments.generate_data --config generate_rlbench \
  --out data/rlbench --episodes 512 --episodes-per-shard 256 --resume --tokenizer-from data/calvin
DATA=(data/calvin data/rlbench)
if [ ! -f data/rlbench/dataset_info.json ]; then
  DATA=(data/calvin)
  echo "== data/rlbench missing: every stage trains on data/calvin alone" | tee -a "$OUT/jobs.txt"
fi

# Phase 1, about 6.5 minutes: the four source runs and the LLM's 2D baseline (the backbone
# issue's 3D-vs-2D comparison, trained beside it on the same data) at once.
job pretrain_small 600 python -m experiments.pretrain --config pretrain_small --data "${DATA[@]}" \
  --workdir runs/pretrain_small --overwrite --loader.workers 4 --loop.max-minutes 5.5 \
  --optimizer.total-steps 6000 --loop.num-steps 6000 --loop.eval-every 3000 \
  --loop.checkpoint-every 3000 &
job pretrain_small_2d 600 python -m experiments.pretrain --config pretrain_small_2d \
  --data "${DATA[@]}" --workdir runs/pretrain_small_2d --overwrite --loader.workers 4 \
  --loop.max-minutes 5.5 --optimizer.total-steps 6000 --loop.num-steps 6000 \
  --loop.eval-every 3000 --loop.checkpoint-every 3000 &
(
  job diffusion_vae 300 python -m experiments.train_diffusion --config diffusion_vae_small \
    --data "${DATA[@]}" --overwrite --loop.max-minutes 2 --optimizer.total-steps 1500 \
    --loop.num-steps 1500 --loop.eval-every 1500 --loop.checkpoint-every 1500
  job diffusion_rgbd 420 python -m experiments.train_diffusion --config diffusion_rgbd_small \
    --data "${DATA[@]}" --overwrite --loop.max-minutes 3 --optimizer.total-steps 2500 \
    --loop.num-steps 2500 --loop.eval-every 2500 --loop.checkpoint-every 2500
) &
job diffusion_point 600 python -m experiments.train_diffusion --config diffusion_point_small \
  --data "${DATA[@]}" --overwrite --loop.max-minutes 5.5 --optimizer.total-steps 1500 \
  --loop.num-steps 1500 --loop.eval-every 1500 --loop.checkpoint-every 1500 &
wait

# Phase 2, about 3.5 minutes: the alignment run, the "Instruct-P2P* / Point-E*" ablation
# (diffusion on its own text conditioning) and both LLMs' offline evaluations at once.
job align_small 360 python -m experiments.align --config align_small --overwrite \
  --loop.max-minutes 2.5 --optimizer.total-steps 1000 --loop.num-steps 1000 \
  --loop.eval-every 1000 --loop.checkpoint-every 1000 &
job align_text 360 python -m experiments.align --config align_small --condition text \
  --workdir runs/align_small_text --overwrite --loop.max-minutes 2.5 \
  --optimizer.total-steps 1000 --loop.num-steps 1000 --loop.eval-every 1000 \
  --loop.checkpoint-every 1000 &
job offline_llm 360 python -m experiments.evaluate --suite offline \
  --checkpoint runs/pretrain_small --out "$OUT/offline_llm" --overwrite &
job offline_llm_2d 360 python -m experiments.evaluate --suite offline \
  --checkpoint runs/pretrain_small_2d --out "$OUT/offline_llm_2d" --overwrite &
wait

# Phase 3, about 4 minutes, at once: the goal and localisation tables of both alignment runs
# (per suite), and the closed loops with and without the imagined goal (the world model samples
# both goals at every call of the imagined-goal policy).
for d in "${DATA[@]}"; do
  s=${d#data/}
  job "world_model_$s" 420 python -m experiments.world_model --checkpoint runs/align_small \
    --data "$d" --out "$OUT/world_model_$s" --overwrite &
  job "world_model_text_$s" 420 python -m experiments.world_model \
    --checkpoint runs/align_small_text --data "$d" --out "$OUT/world_model_text_$s" --overwrite &
done
job calvin_imagined 420 python -m experiments.evaluate --suite calvin --policy world_model \
  --checkpoint runs/align_small --chains 32 --out "$OUT/calvin_imagined" --overwrite &
job calvin_no_goal 420 python -m experiments.evaluate --suite calvin --policy world_model \
  --checkpoint runs/align_small --chains 32 --no-imagine-goal --out "$OUT/calvin_no_goal" \
  --overwrite &
if [ ${#DATA[@]} -gt 1 ]; then
  job rlbench_imagined 420 python -m experiments.evaluate --suite rlbench --policy world_model \
    --checkpoint runs/align_small --episodes 16 --out "$OUT/rlbench_imagined" --overwrite &
  job rlbench_no_goal 420 python -m experiments.evaluate --suite rlbench --policy world_model \
    --checkpoint runs/align_small --episodes 16 --no-imagine-goal --out "$OUT/rlbench_no_goal" \
    --overwrite &
fi
wait
echo "ALL DONE" >>"$OUT/jobs.txt"
