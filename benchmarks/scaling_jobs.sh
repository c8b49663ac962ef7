#!/usr/bin/env bash
# The multi-GPU scaling issue's runs, for one host with N >= 2 GPUs (not yet run: no such machine
# has been available). Each job logs to OUT/NAME.log and notes its exit status and seconds in
# OUT/jobs.txt; JSON results land under OUT.
#
#     bash benchmarks/scaling_jobs.sh [OUT]      # default OUT: runs/scaling
#
# 1. `bench train` with the same global batch on 1, 2, ... N GPUs (data parallel): step time,
#    tokens/s and MFU per GPU; scaling efficiency = throughput(N) / (N x throughput(1)).
# 2. 50 pretraining steps on 1 GPU and on N GPUs (data axis only, then data x fsdp), same seed
#    and global batch: the losses must agree step by step within bf16 noise (compared at the end).
# 3. `bench rollout` on 1000 expert chains with the worlds on 1, 2, ... N GPUs.
set -uo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-runs/scaling}
mkdir -p "$OUT"
N=$(nvidia-smi --list-gpus | wc -l)
[ "$N" -ge 2 ] || { echo "needs at least 2 GPUs, found $N" >&2; exit 1; }
COUNTS=$(python3 -c "print(' '.join(str(c) for c in (1, 2, 4, 8) if c <= $N))")

. benchmarks/job.sh

for c in $COUNTS; do  # the small config at batch 128 (launch-bound at 32 on one GPU)
  job "train_${c}gpu" 400 python -m experiments.bench train --preset small --sampler voxel \
    --batch-size 128 --recon.weight 1 --devices "$c" --json "$OUT/train_${c}gpu.json"
done

job generate 420 python -m experiments.generate_data --config generate_calvin --out data/calvin \
  --episodes 256 --episodes-per-shard 128 --resume
steps=(--optimizer.total-steps 1000 --loop.num-steps 50 --loop.log-every 1 --loop.eval-every 50
  --loop.checkpoint-every 50 --loop.no-progress --overwrite)
job loss_1gpu 600 env CUDA_VISIBLE_DEVICES=0 python -m experiments.pretrain \
  --config pretrain_small --workdir runs/scaling_1gpu "${steps[@]}"
job loss_data 600 python -m experiments.pretrain --config pretrain_small \
  --workdir runs/scaling_data "${steps[@]}"
job loss_fsdp 600 python -m experiments.pretrain --config pretrain_small \
  --workdir runs/scaling_fsdp --mesh.fsdp 2 "${steps[@]}"
python3 - "$OUT" <<'EOF' | tee "$OUT/loss_agreement.txt"
import json, sys
def losses(run):
    rows = [json.loads(l) for l in open(f"runs/{run}/metrics.jsonl")]
    return {r["step"]: r["loss"] for r in rows if "loss" in r}
base = losses("scaling_1gpu")
for run in ("scaling_data", "scaling_fsdp"):
    other = losses(run)
    rel = max(abs(other[s] - base[s]) / abs(base[s]) for s in base if s in other)
    print(f"{run}: {len(other)} steps, largest relative loss difference to 1 GPU {rel:.2e}")
EOF

for c in $COUNTS; do
  job "rollout_${c}gpu" 600 python -m experiments.bench rollout --batch-sizes 1000 --length 5 \
    --steps 360 --repeats 1 --devices "$c" --json "$OUT/rollout_${c}gpu.json"
done
