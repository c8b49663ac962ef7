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
from vla3d_jax.train.pretrain import PretrainConfig, run_pretrain


def main(argv: list[str] | None = None) -> dict:
    cfg = configs.cli(PretrainConfig, argv, default="pretrain_debug")
    enable_compilation_cache()
    final = run_pretrain(cfg)
    shown = {k: round(v, 4) for k, v in sorted(final.items()) if "loss" in k or "accuracy" in k}
    print(f"{cfg.workdir}: {shown}")
    return final


if __name__ == "__main__":
    main()
