"""The LLM pretraining stage: the 3D-VLA model (3D encoder -> Q-Former -> T5) trained on the
embodied instruction dataset with the generic loop.

    run_pretrain(get_config("pretrain_debug"))

The tokenizer comes from the (first) dataset directory, so ids match what the loader produces;
the checkpoint's assets carry the config, the tokenizer and the dataset statistics, so a
checkpoint describes itself.
"""

import dataclasses
import json
from pathlib import Path
from typing import Any

import jax
from flax import nnx

from vla3d_jax import sharding
from vla3d_jax.data.pipeline import Loader, LoaderConfig, dataset_info
from vla3d_jax.models import freeze
from vla3d_jax.models import vla as vla_lib
from vla3d_jax.models.encoder3d import SAMPLERS
from vla3d_jax.models.scene_recon import SceneReconConfig
from vla3d_jax.sharding import MeshConfig
from vla3d_jax.tokenizer import Tokenizer
from vla3d_jax.tokens import BoxBounds
from vla3d_jax.train import checkpoint as ckpt_lib
from vla3d_jax.train.loop import LoopConfig, held_out_eval, train
from vla3d_jax.train.optimizer import OptimizerConfig, make_optimizer

PRESETS = ("debug", "small")


@dataclasses.dataclass(frozen=True)
class PretrainConfig:
    """LLM-stage pretraining of the 3D-VLA model."""

    data: tuple[str, ...] = ("data/calvin",)  # generated dataset directories (mixed by sqrt size)
    workdir: str = "runs/pretrain"  # checkpoints, metrics.jsonl, tensorboard/
    model: str = "small"  # VLAConfig preset: "debug" or "small"
    mode: str = "3d"  # "3d", or "2d" for the paper's 2D baseline (no depth, no 3D positions)
    sampler: str = "fps"  # the 3D encoder's point sampler: "fps" or "voxel" (Encoder3DConfig)
    freeze: str = "all"  # trainable parameters: "all" or "paper" (T5 frozen but its embeddings)
    # Auxiliary scene reconstruction from the scene embeddings (`--recon.weight 1` turns it on)
    recon: SceneReconConfig = SceneReconConfig()
    dtype: str = "auto"  # compute dtype: "auto" = bfloat16 on accelerators, float32 on CPU
    loader: LoaderConfig = LoaderConfig(batch_size=32, goal_fields=False)
    optimizer: OptimizerConfig = OptimizerConfig(
        peak_lr=3e-4, warmup_steps=200, total_steps=4000, grad_clip_norm=1.0
    )
    loop: LoopConfig = LoopConfig(num_steps=4000, log_every=25, eval_every=500)
    eval_batches: int = 8  # held-out (val split) batches per evaluation
    mesh: MeshConfig = MeshConfig()
    resume: bool = False  # continue the run in `workdir`
    overwrite: bool = False  # start over in an existing `workdir`

    def __post_init__(self):
        if self.model not in PRESETS:
            raise ValueError(f"PretrainConfig.model must be one of {PRESETS}, got {self.model!r}")
        if self.sampler not in SAMPLERS:
            raise ValueError(
                f"PretrainConfig.sampler must be one of {SAMPLERS}, got {self.sampler!r}"
            )
        if self.freeze not in ("all", "paper"):
            raise ValueError(f"PretrainConfig.freeze must be 'all' or 'paper', got {self.freeze!r}")
        if not self.data:
            raise ValueError("PretrainConfig.data must name at least one dataset directory")
        if self.resume and self.overwrite:
            raise ValueError("PretrainConfig: --resume and --overwrite exclude each other")


def compute_dtype(name: str) -> str:
    if name != "auto":
        return name
    return "float32" if jax.default_backend() == "cpu" else "bfloat16"


def model_config(
    cfg: PretrainConfig, tokenizer: Tokenizer, features: dict[str, Any], box_bounds: BoxBounds
) -> vla_lib.VLAConfig:
    """The VLAConfig for the dataset's views and image size (`features` of its info), its
    workspace (`box_bounds`, the `<loc>` bounds, which the 3D encoder's voxel coordinates and
    the reconstruction head's cells then cover) and the tokenizer's ids."""
    h, w = features["image_size"]
    preset = getattr(vla_lib.VLAConfig, cfg.model)
    base = preset(
        num_views=len(features["views"]),
        height=h,
        width=w,
        mode=cfg.mode,
        dtype=compute_dtype(cfg.dtype),
        max_scenes=cfg.loader.max_scenes,
        recon=cfg.recon,
    )
    # No padded rows: free decoding could emit ids the tokenizer cannot decode.
    return base.with_encoder(sampler=cfg.sampler, bounds=box_bounds).with_tokenizer(tokenizer)


def dataset_workspace(info: dict[str, Any]) -> BoxBounds:
    """The `<loc>` bounds a dataset was written with (its info's templates.box_bounds)."""
    return BoxBounds(**info["config"]["templates"]["box_bounds"])


def load_dataset_tokenizer(directory: str | Path) -> Tokenizer:
    path = Path(directory) / "tokenizer"
    if not path.is_dir():
        raise FileNotFoundError(f"{directory}: no tokenizer/ directory; was it generated here?")
    return Tokenizer.load(path)


class _HeldOut:
    """A fresh iterable over the first `n` validation batches each call."""

    def __init__(self, cfg: PretrainConfig, tokenizer: Tokenizer):
        self.cfg, self.tokenizer = cfg, tokenizer

    def __call__(self):
        loader_cfg = dataclasses.replace(self.cfg.loader, num_epochs=1, seed=0, workers=0)
        loader = Loader(self.cfg.data, "val", loader_cfg, self.tokenizer)
        for _, batch in zip(range(self.cfg.eval_batches), loader, strict=False):
            yield batch


def run_pretrain(cfg: PretrainConfig) -> dict[str, float]:
    """Train (or resume) the model; return the final metrics."""
    tokenizer = load_dataset_tokenizer(cfg.data[0])
    infos = [dataset_info(d) for d in cfg.data]
    workspace = dataset_workspace(infos[0])
    for d, info in zip(cfg.data[1:], infos[1:], strict=True):
        other = load_dataset_tokenizer(d)
        if other.to_bytes() != tokenizer.to_bytes():
            raise ValueError(
                f"{d}: its tokenizer differs from {cfg.data[0]}'s; datasets trained together must "
                "share one (generate the others with --tokenizer-from FIRST_DATASET)"
            )
        if dataset_workspace(info) != workspace:
            raise ValueError(
                f"{d}: its workspace (templates.box_bounds) {dataset_workspace(info)} differs "
                f"from {cfg.data[0]}'s {workspace}; datasets trained together must share one"
            )
    vcfg = model_config(cfg, tokenizer, infos[0]["features"], workspace)
    mesh = sharding.make_mesh(cfg.mesh)

    def model_fn(rngs: nnx.Rngs):
        return vcfg.create(rngs)

    trainable = None if cfg.freeze == "all" else _paper_mask
    optimizer = make_optimizer(cfg.optimizer, trainable)
    train_iter = Loader(cfg.data, "train", cfg.loader, tokenizer)
    eval_fn = held_out_eval(
        vla_lib.eval_loss_fn, _HeldOut(cfg, tokenizer), mesh, quick_compile=cfg.loop.quick_compile
    )
    assets = {
        "config": json.loads(json.dumps(dataclasses.asdict(cfg))),
        "tokenizer": ckpt_lib.encode_bytes(tokenizer.to_bytes()),
        "dataset_statistics": [info["statistics"] for info in infos],
        "dataset_features": infos[0]["features"],
        "action_bounds": infos[0]["config"]["templates"]["action_bounds"],
        "box_bounds": dataclasses.asdict(workspace),
    }
    return train(
        cfg.loop,
        cfg.workdir,
        model_fn=model_fn,
        optimizer=optimizer,
        loss_fn=vla_lib.loss_fn,
        train_iter=train_iter,
        mesh=mesh,
        assets=assets,
        eval_fn=eval_fn,
        mesh_cfg=cfg.mesh,
        resume=cfg.resume,
        overwrite=cfg.overwrite,
    )


def _paper_mask(params):
    return freeze.trainable_mask(params, "paper")


def run_config(run: dict[str, Any]) -> PretrainConfig:
    """The parts of a pretraining run's stored config (checkpoint assets) that shape its model.
    Runs saved before the point sampler was a choice used farthest-point sampling; runs saved
    before the reconstruction head existed have none."""
    return PretrainConfig(
        data=tuple(run["data"]),
        model=run["model"],
        mode=run["mode"],
        sampler=run.get("sampler", "fps"),
        recon=SceneReconConfig(**run.get("recon", {})),
        dtype=run["dtype"],
        loader=LoaderConfig(max_scenes=run["loader"]["max_scenes"]),
    )


def run_model_config(run_assets: dict[str, Any], tokenizer: Tokenizer) -> vla_lib.VLAConfig:
    """The VLAConfig of a pretraining run from its checkpoint assets (its stored config and the
    dataset features and workspace it trained on). Alignment runs saved before they copied the
    workspace into their "llm" assets trained on data of the generic `BoxBounds()`."""
    stored = run_assets.get("box_bounds")
    bounds = BoxBounds() if stored is None else BoxBounds(**stored)
    return model_config(
        run_config(run_assets["config"]), tokenizer, run_assets["dataset_features"], bounds
    )


def model_from_checkpoint(workdir: str | Path, step: int | None = None):
    """(VLAConfig, tokenizer, params as host arrays, assets) of a pretraining checkpoint.

    The model config is rebuilt from the run's preset, mode and dtype, the dataset features and
    the tokenizer stored in the checkpoint, exactly as training built it."""
    directory = Path(workdir) / "checkpoints"
    assets = ckpt_lib.restore_assets(directory, step)
    if "tokenizer" not in assets or "config" not in assets:
        raise ValueError(f"{workdir}: not a pretraining checkpoint (assets lack config/tokenizer)")
    tokenizer = Tokenizer.from_bytes(ckpt_lib.decode_bytes(assets["tokenizer"]))
    vcfg = run_model_config(assets, tokenizer)
    params = ckpt_lib.restore_params_only(directory, step)
    return vcfg, tokenizer, params, assets
