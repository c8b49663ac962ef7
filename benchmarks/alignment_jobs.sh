#!/usr/bin/env bash
# The alignment stage's GPU results (the world-model issue) in one session of about 22 minutes
# on one H100 or H200: a CALVIN-like and an RLBench-like dataset (one tokenizer), then the LLM
# and the three diffusion stages on both, sharing the GPU; then the alignment run and its two
# ablations (diffusion on its own text conditioning; the predicted boxes in the goal prompt)
# with the LLM's offline evaluation; then the goal tables of all three runs per suite and the
# closed loops of both suites with and without the imagined goal, all at once. Training stages
# stop at a time limit (`--loop.max-minutes`, counted after the first compiled step; the last
# step is evaluated and saved): the numbers are a first GPU table, not converged models. A job
# cut by its own time limit still leaves a checkpoint (the loop saves on SIGINT), so the
# stages after it run on what it trained. Processes sharing the GPU compile slowly (on one
# H100, five training processes took 4 minutes to their first step), so GPU autotuning is off
# (`--xla_gpu_autotune_level=0`: compile time over kernel choice, for these short runs).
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
export XLA_FLAGS="${XLA_FLAGS:-} --xla_gpu_autotune_level=0"

# About 4 minutes on one H100 (1,024 + 512 episodes took 254 + 166 s).
job generate_calvin 300 python -m experiments.generate_data --config generate_calvin \
  --out data/calvin --episodes 512 --episodes-per-shard 256 --resume
job generate_rlbench 240 python -m experiments.generate_data --config generate_rlbench \
  --out data/rlbench --episodes 192 --episodes-per-shard 192 --resume --tokenizer-from data/calvin
DATA=(data/calvin data/rlbench)
if [ ! -f data/rlbench/dataset_info.json ]; then
  DATA=(data/calvin)
  echo "== data/rlbench missing: every stage trains on data/calvin alone" | tee -a "$OUT/jobs.txt"
fi

# Phase 1, about 8 minutes: the LLM, the autoencoder then the RGB-D model, and the point model,
# at once (each in its own process).
job pretrain_small 450 python -m experiments.pretrain --config pretrain_small --data "${DATA[@]}" \
  --workdir runs/pretrain_small --overwrite --loader.workers 4 --loop.max-minutes 3.5 \
  --optimizer.total-steps 3000 --loop.num-steps 3000 --loop.eval-every 3000 \
  --loop.checkpoint-every 3000 &
(
  job diffusion_vae 240 python -m experiments.train_diffusion --config diffusion_vae_small \
    --data "${DATA[@]}" --overwrite --loop.max-minutes 1.25 --optimizer.total-steps 1000 \
    --loop.num-steps 1000 --loop.eval-every 1000 --loop.checkpoint-every 1000
  job diffusion_rgbd 270 python -m experiments.train_diffusion --config diffusion_rgbd_small \
    --data "${DATA[@]}" --overwrite --loop.max-minutes 2 --optimizer.total-steps 2000 \
    --loop.num-steps 2000 --loop.eval-every 2000 --loop.checkpoint-every 2000
) &
job diffusion_point 450 python -m experiments.train_diffusion --config diffusion_point_small \
  --data "${DATA[@]}" --overwrite --loop.max-minutes 3.5 --optimizer.total-steps 1500 \
  --loop.num-steps 1500 --loop.eval-every 1500 --loop.checkpoint-every 1500 &
wait

# Phase 2, about 4.5 minutes, at once: the alignment run, the "Instruct-P2P* / Point-E*"
# ablation (diffusion on its own text conditioning), the predicted-box ablation (the goal
# prompt's instruction holds the objects' boxes, which the loop takes from its localisation
# step; the main run's goal prompt has none), and the LLM's offline evaluation.
ALIGN=(--overwrite --loop.max-minutes 1.5 --optimizer.total-steps 800 --loop.num-steps 800
  --loop.eval-every 800 --loop.checkpoint-every 800)
job align_small 270 python -m experiments.align --config align_small "${ALIGN[@]}" &
job align_text 270 python -m experiments.align --config align_small --condition text \
  --workdir runs/align_small_text "${ALIGN[@]}" &
job align_boxes 270 python -m experiments.align --config align_small --goal-boxes prompt \
  --workdir runs/align_small_boxes "${ALIGN[@]}" &
job offline_llm 300 python -m experiments.evaluate --suite offline \
  --checkpoint runs/pretrain_small --out "$OUT/offline_llm" --overwrite &
wait

# Phase 3, about 6 minutes, at once: the goal and localisation tables of the three alignment
# runs per suite (one process per run, the suites one after the other: the second reuses the
# first's compiled programs from the compilation cache), and the closed loops with and without
# the imagined goal (the world model samples both goals at every call of the imagined-goal
# policy), in two chunks each, so that a loop cut by its limit still reports its first chunk.
for run in align_small align_small_text align_small_boxes; do
  (
    for d in "${DATA[@]}"; do
      name="world_model${run#align_small}_${d#data/}"  # world_model_calvin, world_model_text_...
      job "$name" 240 python -m experiments.world_model --checkpoint "runs/$run" --data "$d" \
        --out "$OUT/$name" --overwrite
    done
  ) &
done
job calvin_imagined 360 python -m experiments.evaluate --suite calvin --policy world_model \
  --checkpoint runs/align_small --chains 32 --chunk 16 --out "$OUT/calvin_imagined" \
  --overwrite &
job calvin_no_goal 360 python -m experiments.evaluate --suite calvin --policy world_model \
  --checkpoint runs/align_small --chains 32 --chunk 16 --no-imagine-goal \
  --out "$OUT/calvin_no_goal" --overwrite &
if [ ${#DATA[@]} -gt 1 ]; then
  job rlbench_imagined 360 python -m experiments.evaluate --suite rlbench --policy world_model \
    --checkpoint runs/align_small --episodes 16 --chunk 32 --out "$OUT/rlbench_imagined" \
    --overwrite &
  job rlbench_no_goal 360 python -m experiments.evaluate --suite rlbench --policy world_model \
    --checkpoint runs/align_small --episodes 16 --chunk 32 --no-imagine-goal \
    --out "$OUT/rlbench_no_goal" --overwrite &
fi
wait
echo "ALL DONE" >>"$OUT/jobs.txt"
