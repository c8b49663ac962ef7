#!/usr/bin/env bash
# The alignment stage's GPU results (the world-model issue) in one session of about 22 minutes
# on one H100 or H200: a CALVIN-like and an RLBench-like dataset (one tokenizer); the LLM and
# the three diffusion stages on both; the alignment run and its two ablations (diffusion on
# its own text conditioning; the predicted boxes in the goal prompt); then the goal tables of
# the three runs per suite and the closed loops of both suites with and without the imagined
# goal. Training stages stop at a time limit
# (`--loop.max-minutes`, counted after the first compiled step; the last step is saved): the
# numbers are a first GPU table, not converged models. A job cut by its own time limit still
# leaves a checkpoint (the loop saves on SIGINT), so the stages after it run on what it trained.
#
# On one H100 (second session of 2026-12-25) the whole list took 19.6 minutes; BUILD_NOTES.md,
# "The alignment tables on one H100", has the results. The order follows the critical path,
# the autoencoder -> RGB-D model chain: there the autoencoder's first step came at 48 s and the
# RGB-D model's at 230 s beside two other stages (its state was ready at 18 s: trained weights
# skip their initialisers and accelerator meshes initialise on the host; before that, building
# the state alone took 3 minutes), and sharing the GPU stretches both (processes on one GPU
# take turns on it, and their compiles share the host's cores). So the
# autoencoder trains on the CALVIN-like data alone, beside the generation of the RLBench-like
# data (GPU-bound, while the autoencoder's compile is host-bound); the RGB-D model starts as
# soon as it is saved, beside the LLM and the point model; neither diffusion stage of the
# chain evaluates itself (the world-model tables measure the goals).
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

# The diffusion and alignment stages decode in loader worker processes: with the decoding
# threads inside the training process, the autoencoder's loop spent 213 ms per step in the host
# call that queues the step (3 ms waiting for the GPU); with 3 workers, 13.5 ms (12.4 steps/s,
# GPU-bound), and the RGB-D model ran 10 steps/s instead of 2.
FEED=(--loader.workers 3 --loader.read-threads 4)

# About 5.5 minutes: 384 + 128 episodes (on one H100, 512 + 192 took 186 + 113 s), the
# autoencoder beside the second.
job generate_calvin 300 python -m experiments.generate_data --config generate_calvin \
  --out data/calvin --episodes 384 --episodes-per-shard 192 --resume
job generate_rlbench 240 python -m experiments.generate_data --config generate_rlbench \
  --out data/rlbench --episodes 128 --episodes-per-shard 128 --resume --tokenizer-from data/calvin &
job diffusion_vae 270 python -m experiments.train_diffusion --config diffusion_vae_small \
  --data data/calvin --overwrite "${FEED[@]}" --loop.max-minutes 1.5 --optimizer.total-steps 1000 \
  --loop.num-steps 1000 --loop.checkpoint-every 1000 --eval-batches 0 &
wait
DATA=(data/calvin data/rlbench)
if [ ! -f data/rlbench/dataset_info.json ]; then
  DATA=(data/calvin)
  echo "== data/rlbench missing: every stage trains on data/calvin alone" | tee -a "$OUT/jobs.txt"
fi

# Phase 1, about 7 minutes: the RGB-D model, the LLM and the point model at once (each in its
# own process). The RGB-D model's limit leaves it 5 minutes to its first step.
job diffusion_rgbd 450 python -m experiments.train_diffusion --config diffusion_rgbd_small \
  --data "${DATA[@]}" --overwrite "${FEED[@]}" --loop.max-minutes 1.75 --optimizer.total-steps 1500 \
  --loop.num-steps 1500 --loop.checkpoint-every 1500 --eval-batches 0 &
job pretrain_small 390 python -m experiments.pretrain --config pretrain_small --data "${DATA[@]}" \
  --workdir runs/pretrain_small --overwrite --loader.workers 2 --loop.max-minutes 3 \
  --optimizer.total-steps 3000 --loop.num-steps 3000 --loop.eval-every 3000 \
  --loop.checkpoint-every 3000 &
job diffusion_point 420 python -m experiments.train_diffusion --config diffusion_point_small \
  --data "${DATA[@]}" --overwrite "${FEED[@]}" --loop.max-minutes 3 --optimizer.total-steps 1500 \
  --loop.num-steps 1500 --loop.eval-every 1500 --loop.checkpoint-every 1500 &
wait

# Phase 2, about 6 minutes, at once (each run's step compiles the LLM and both goal models
# together: on the 2-core CPU development machine the state of `align_small` was ready at 16 s and
# its first step done at 100 s): the alignment run, the "Instruct-P2P* / Point-E*"
# ablation (diffusion on its own text conditioning) and the predicted-box ablation (the goal
# prompt's instruction holds the objects' boxes, which the loop takes from its localisation
# step; the main run's goal prompt has none: 8 more tokens per object, so its prompts may take
# 96 tokens, which its world-model loop then uses too). The LLM's offline evaluation is left
# to the backbone's job list (`accelerator_jobs.sh`): here it would share the GPU and the
# host's cores with the three compiles of the critical path.
ALIGN=("${FEED[@]}" --overwrite --loop.max-minutes 1.25 --optimizer.total-steps 800 --loop.num-steps 800
  --loop.eval-every 800 --loop.checkpoint-every 800 --eval-batches 1)
job align_small 420 python -m experiments.align --config align_small "${ALIGN[@]}" &
job align_text 420 python -m experiments.align --config align_small --condition text \
  --workdir runs/align_small_text "${ALIGN[@]}" &
job align_boxes 420 python -m experiments.align --config align_small --goal-boxes prompt \
  --workdir runs/align_small_boxes --loader.max-prompt-tokens 96 "${ALIGN[@]}" &
wait

# Phase 3, about 5 minutes, at once: the goal and localisation tables of the three alignment
# runs per suite (one process per run, the suites one after the other: the second reuses the
# first's compiled programs from the compilation cache), and the closed loops with and without
# the imagined goal (the world model samples both goals at every call of the imagined-goal
# policy), in two chunks each, so that a loop cut by its limit still reports its first chunk.
for run in align_small align_small_text align_small_boxes; do
  (
    for d in "${DATA[@]}"; do
      name="world_model${run#align_small}_${d#data/}"  # world_model_calvin, world_model_text_...
      job "$name" 180 python -m experiments.world_model --checkpoint "runs/$run" --data "$d" \
        --out "$OUT/$name" --overwrite
    done
  ) &
done
job calvin_imagined 300 python -m experiments.evaluate --suite calvin --policy world_model \
  --checkpoint runs/align_small --chains 32 --chunk 16 --out "$OUT/calvin_imagined" \
  --overwrite &
job calvin_no_goal 300 python -m experiments.evaluate --suite calvin --policy world_model \
  --checkpoint runs/align_small --chains 32 --chunk 16 --no-imagine-goal \
  --out "$OUT/calvin_no_goal" --overwrite &
if [ ${#DATA[@]} -gt 1 ]; then
  job rlbench_imagined 300 python -m experiments.evaluate --suite rlbench --policy world_model \
    --checkpoint runs/align_small --episodes 16 --chunk 32 --out "$OUT/rlbench_imagined" \
    --overwrite &
  job rlbench_no_goal 300 python -m experiments.evaluate --suite rlbench --policy world_model \
    --checkpoint runs/align_small --episodes 16 --chunk 32 --no-imagine-goal \
    --out "$OUT/rlbench_no_goal" --overwrite &
fi
wait
echo "ALL DONE" >>"$OUT/jobs.txt"
