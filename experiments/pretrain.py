"""Pretrain the 3D-VLA model (3D encoder -> Q-Former -> T5) on a generated dataset.

    python -m experiments.generate_data --config generate_debug        # data/debug, CPU minutes
    python -m experiments.pretrain --config pretrain_debug --overwrite  # falling loss on CPU
    python -m experiments.pretrain --config pretrain_small --data data/calvin --workdir DIR
    python -m experiments.pretrain --config pretrain_small --workdir DIR --resume

Writes Orbax checkpoints (with config, tokenizer and dataset statistics), metrics.jsonl and
TensorBoard logs into --workdir; refuses an existing one unless --resume or --overwrite.
"""

from vla3d_jax import configs
from vla3d_jax.runtime import enable_compilation_cache
from vla3d_jax.train.metrics_log import read_metrics
from vla3d_jax.train.pretrain import PretrainConfig, run_pretrain


def main(argv: list[str] | None = None) -> dict:
    cfg = configs.cli(PretrainConfig, argv, default="pretrain_debug")
    enable_compilation_cache()
    final = run_pretrain(cfg)
    rows = [r for r in read_metrics(cfg.workdir) if "loss" in r]
    curve = ", ".join(f"{r['step']}: {r['loss']:.3f}" for r in rows[:: max(1, len(rows) // 8)])
    print(f"training loss by step: {curve}")
    evals = {k[5:]: round(v, 3) for k, v in sorted(final.items()) if k.startswith("eval/loss")}
    print(f"held-out loss: {evals}")
    print(
        f"token accuracy: train {final.get('accuracy', float('nan')):.3f}, held-out "
        f"{final.get('eval/accuracy', float('nan')):.3f}; checkpoints in {cfg.workdir}"
    )
    return final


if __name__ == "__main__":
    main()
