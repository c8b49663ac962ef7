"""Export the trained policy step with `jax.export` (cpu, cuda and tpu in one artifact).

    python -m experiments.export --checkpoint runs/pretrain_small --out exported/
    python examples/run_exported_policy.py exported/ --instruction "open the drawer"
    python -m experiments.export --checkpoint runs/align_small --out exported_wm/ --world-model

The artifact holds the serialized function (symbolic batch size), the parameters as safetensors,
the tokenizer and a manifest (input / output specs, vocabulary hash, action bounds, dataset
statistics, JAX version, platforms). With `--world-model` (an alignment run) the artifact holds
the world-model loop's four steps instead (`vla3d_jax.export.world_model`).
"""

import dataclasses

import tyro

from vla3d_jax.export.artifact import PLATFORMS, export_policy
from vla3d_jax.export.policy import PolicyConfig, from_checkpoint
from vla3d_jax.runtime import enable_compilation_cache


@dataclasses.dataclass(frozen=True)
class ExportConfig:
    """Export a pretraining checkpoint's policy step."""

    checkpoint: str  # the pretraining workdir
    out: str  # artifact directory
    policy: PolicyConfig = PolicyConfig()
    platforms: tuple[str, ...] = PLATFORMS  # lowering targets in the one artifact
    step: int | None = None  # checkpoint step (default: the latest)
    world_model: bool = False  # export an alignment run's world-model loop instead


def main(argv: list[str] | None = None) -> dict:
    cfg = tyro.cli(ExportConfig, args=argv)
    enable_compilation_cache()
    if cfg.world_model:
        from vla3d_jax.export.world_model import export_world_model
        from vla3d_jax.infer import WorldModel, WorldModelConfig

        loop = WorldModelConfig(
            action_units=cfg.policy.max_units, max_prompt_tokens=cfg.policy.max_prompt_tokens
        )
        manifest = export_world_model(
            WorldModel.from_checkpoint(cfg.checkpoint, loop, cfg.step), cfg.out, cfg.platforms
        )
        print(f"{cfg.out}: world-model steps {sorted(manifest['steps'])} for "
              f"{manifest['platforms']}, {manifest['num_params']:,} parameters")  # fmt: skip
        return manifest
    policy = from_checkpoint(cfg.checkpoint, cfg.policy, cfg.step)
    manifest = export_policy(policy, cfg.out, cfg.platforms)
    print(
        f"{cfg.out}: policy step for {manifest['platforms']}, {manifest['num_params']:,} "
        f"parameters, views {manifest['views']}, up to {cfg.policy.max_units} actions per call"
    )
    return manifest


if __name__ == "__main__":
    main()
