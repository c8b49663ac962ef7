#!/usr/bin/env bash
# The alignment stage's GPU results (the world-model issue) in one session of about 25 minutes
# on one H100 or H200: a CALVIN-like and an RLBench-like dataset (one tokenizer), then the LLM
# and the three diffusion stages on both, sharing the GPU; then the alignment run, its
# text-conditioning ablation and the LLM's offline evaluation; then the goal tables and the
# closed loops of both suites with and without the imagined goal, all at once. Training stages
# stop at a time limit (`--loop.max-minutes`, counted after the first compiled step; the last
# step is evaluated and saved): the numbers are a first GPU table, not converged models. A job
# cut by its own time limit still leaves a checkpoint (the loop saves on SIGINT), so the
# stages after it run on what it trained. Processes sharing the GPU compile slowly (on one
# H100, four training processes took 4 minutes to their first step): the limits allow 5.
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

# About 5.5 minutes on one H100 (1,024 + 512 episodes took 254 + 166 s).
job generate_calvin 420 python -m experiments.generate_data --config generate_calvin \
  --out data/calvin --episodes 768 --episodes-per-shard 256 --resume
job generate_rlbench 300 python -m experiments.generate_data --config generate_rlbench \
  --out data/rlbench --episodes 256 --episodes-per-shard 256 --resume --tokenizer-from data/calvin
DATA=(data/calvin data/rlbench)
if [ ! -f data/rlbench/dataset_info.json ]; then
  DATA=(data/calvin)
  echo "== data/rlbench missing: every stage trains on data/calvin alone" | tee -a "$OUT/jobs.txt"
fi

# Phase 1, about 9 minutes: the four source runs at once (each in its own process).
job pretrain_small 570 python -m experiments.pretrain --config pretrain_small --data "${DATA[@]}" \
  --workdir runs/pretrain_small --overwrite --loader.workers 4 --loop.max-minutes 4 \
  --optimizer.total-steps 6000 --loop.num-steps 6000 --loop.eval-every 3000 \
  --loop.checkpoint-every 3000 &
(
  job diffusion_vae 270 python -m experiments.train_diffusion --config diffusion_vae_small \
    --data "${DATA[@]}" --overwrite --loop.max-minutes 1.5 --optimizer.total-steps 1500 \
    --loop.num-steps 1500 --loop.eval-every 1500 --loop.checkpoint-every 1500
  job diffusion_rgbd 300 python -m experiments.train_diffusion --config diffusion_rgbd_small \
    --data "${DATA[@]}" --overwrite --loop.max-minutes 2.5 --optimizer.total-steps 2500 \
    --loop.num-steps 2500 --loop.eval-every 2500 --loop.checkpoint-every 2500
) &
job diffusion_point 570 python -m experiments.train_diffusion --config diffusion_point_small \
  --data "${DATA[@]}" --overwrite --loop.max-minutes 4 --optimizer.total-steps 1500 \
  --loop.num-steps 1500 --loop.eval-every 1500 --loop.checkpoint-every 1500 &
wait

# Phase 2, about 5 minutes: the alignment run, the "Instruct-P2P* / Point-E*" ablation
# (diffusion on its own text conditioning) and the LLM's offline evaluation at once.
job align_small 330 python -m experiments.align --config align_small --overwrite \
  --loop.max-minutes 2 --optimizer.total-steps 1000 --loop.num-steps 1000 \
  --loop.eval-every 1000 --loop.checkpoint-every 1000 &
job align_text 330 python -m experiments.align --config align_small --condition text \
  --workdir runs/align_small_text --overwrite --loop.max-minutes 2 \
  --optimizer.total-steps 1000 --loop.num-steps 1000 --loop.eval-every 1000 \
  --loop.checkpoint-every 1000 &
job offline_llm 360 python -m experiments.evaluate --suite offline \
  --checkpoint runs/pretrain_small --out "$OUT/offline_llm" --overwrite &
wait

# Phase 3, about 5 minutes, at once: the goal and localisation tables of both alignment runs
# (per suite), and the closed loops with and without the imagined goal (the world model samples
# both goals at every call of the imagined-goal policy), in two chunks each, so that a loop cut
# by its limit still reports its first chunk.
for d in "${DATA[@]}"; do
  s=${d#data/}
  job "world_model_$s" 420 python -m experiments.world_model --checkpoint runs/align_small \
    --data "$d" --out "$OUT/world_model_$s" --overwrite &
  job "world_model_text_$s" 420 python -m experiments.world_model \
    --checkpoint runs/align_small_text --data "$d" --out "$OUT/world_model_text_$s" --overwrite &
done
job calvin_imagined 420 python -m experiments.evaluate --suite calvin --policy world_model \
  --checkpoint runs/align_small --chains 32 --chunk 16 --out "$OUT/calvin_imagined" \
  --overwrite &
job calvin_no_goal 420 python -m experiments.evaluate --suite calvin --policy world_model \
  --checkpoint runs/align_small --chains 32 --chunk 16 --no-imagine-goal \
  --out "$OUT/calvin_no_goal" --overwrite &
if [ ${#DATA[@]} -gt 1 ]; then
  job rlbench_imagined 420 python -m experiments.evaluate --suite rlbench --policy world_model \
    --checkpoint runs/align_small --episodes 16 --chunk 32 --out "$OUT/rlbench_imagined" \
    --overwrite &
  job rlbench_no_goal 420 python -m experiments.evaluate --suite rlbench --policy world_model \
    --checkpoint runs/align_small --episodes 16 --chunk 32 --no-imagine-goal \
    --out "$OUT/rlbench_no_goal" --overwrite &
fi
wait
echo "ALL DONE" >>"$OUT/jobs.txt"
