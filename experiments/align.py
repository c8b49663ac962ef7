"""Align the pretrained LLM with the goal diffusion models (projector, token rows, LoRA).

    python -m experiments.align --config align_debug --overwrite        # after the debug stages
    python -m experiments.align --config align_small --workdir DIR
    python -m experiments.align --config align_small --condition text --workdir DIR  # ablation
    python -m experiments.align --config align_small --goal-boxes none --workdir DIR # ablation
    python -m experiments.align --config align_small --workdir DIR --resume

Needs the LLM run (`experiments.pretrain`) and the RGB-D and point goal runs
(`experiments.train_diffusion`): `--llm-workdir`, `--rgbd-workdir`, `--point-workdir`. Writes
Orbax checkpoints (with every source run's description), metrics.jsonl and TensorBoard logs into
--workdir; refuses an existing one unless --resume or --overwrite. Then run the world-model loop:
`python -m experiments.world_model --checkpoint DIR`.
"""

from vla3d_jax import configs
from vla3d_jax.runtime import enable_compilation_cache
from vla3d_jax.train.align import AlignConfig, run_align
from vla3d_jax.train.metrics_log import read_metrics


def main(argv: list[str] | None = None) -> dict:
    cfg = configs.cli(AlignConfig, argv, default="align_debug")
    enable_compilation_cache()
    final = run_align(cfg)
    rows = [r for r in read_metrics(cfg.workdir) if r.get("loss") is not None]
    step = max(1, len(rows) // 8)
    for name in ("loss", "lm_loss", "rgbd_loss", "point_loss"):
        curve = ", ".join(f"{r['step']}: {r[name]:.4f}" for r in rows[::step] if name in r)
        print(f"{name} by step: {curve}")
    held = {k[5:]: round(v, 4) for k, v in sorted(final.items())
            if k in ("eval/loss", "eval/lm_loss", "eval/rgbd_loss", "eval/point_loss")}  # fmt: skip
    print(f"held-out: {held}; checkpoints in {cfg.workdir}")
    return final


if __name__ == "__main__":
    main()
