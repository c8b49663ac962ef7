"""Train the goal diffusion models: the RGB-D autoencoder, then the RGB-D goal model on top of it,
and the point-cloud goal model, on a generated dataset.

    python -m experiments.generate_data --config generate_debug               # data/debug
    python -m experiments.train_diffusion --config diffusion_vae_debug --overwrite
    python -m experiments.train_diffusion --config diffusion_rgbd_debug --overwrite
    python -m experiments.train_diffusion --config diffusion_point_debug --overwrite

    python -m experiments.generate_data --config generate_calvin              # data/calvin
    python -m experiments.train_diffusion --config diffusion_vae_small --workdir runs/vae
    python -m experiments.train_diffusion --config diffusion_rgbd_small --vae-workdir runs/vae
    python -m experiments.train_diffusion --config diffusion_point_small --resume

Writes Orbax checkpoints (model config, tokenizer, dataset features), metrics.jsonl and
TensorBoard logs into --workdir; refuses an existing one unless --resume or --overwrite. Prints
the training loss curve and the held-out table (each metric next to the copy-the-initial-state
baseline). `python -m experiments.diffusion_eval --workdir DIR --out grid.png` draws goals.
"""

from vla3d_jax import configs
from vla3d_jax.runtime import enable_compilation_cache
from vla3d_jax.train.diffusion import DiffusionConfig, run_diffusion
from vla3d_jax.train.diffusion_eval import report_table
from vla3d_jax.train.metrics_log import read_metrics


def main(argv: list[str] | None = None) -> dict:
    cfg = configs.cli(DiffusionConfig, argv, default="diffusion_vae_debug")
    enable_compilation_cache()
    final = run_diffusion(cfg)
    rows = [r for r in read_metrics(cfg.workdir) if r.get("loss") is not None]
    curve = ", ".join(f"{r['step']}: {r['loss']:.4f}" for r in rows[:: max(1, len(rows) // 10)])
    print(f"training loss by step: {curve}")
    if not cfg.eval_batches:
        print(f"no held-out evaluation (eval_batches 0); checkpoints in {cfg.workdir}")
        return final
    print(f"held-out ({cfg.kind}, {cfg.eval_batches} val batches, {cfg.eval_steps} DDIM steps):")
    print(report_table(cfg.kind, final))
    print(f"held-out loss {final['eval/loss']:.4f}; checkpoints in {cfg.workdir}")
    return final


if __name__ == "__main__":
    main()
