"""The diffusion training stage: the RGB-D autoencoder, then the RGB-D and the point-cloud goal
models, each trained on the goal samples of generated datasets with the generic loop.

    run_diffusion(get_config("diffusion_vae_debug"))      # kind "vae": AutoencoderKL
    run_diffusion(get_config("diffusion_rgbd_debug"))     # kind "rgbd": needs the VAE run
    run_diffusion(get_config("diffusion_point_debug"))    # kind "point"

The RGB-D model freezes the autoencoder of `vae_workdir` and scales its latents to unit variance
(measured on the first training batches, stored in the model config). `init_from` starts from
another run of the same kind; with `lora_rank > 0` only LoRA adapters on its attention layers
train. Checkpoints carry the built model config, the tokenizer and the dataset features, so
`model_from_checkpoint` rebuilds the model without the dataset. Held-out evaluation samples goals
on the val split and reports each metric next to the copy-the-initial-state baseline
(`train.diffusion_eval`).
"""

import dataclasses
import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from vla3d_jax import sharding
from vla3d_jax.data.pipeline import Loader, LoaderConfig, dataset_info
from vla3d_jax.models import lora
from vla3d_jax.models.diffusion.goal import (
    GoalDiffusion,
    PointGoalConfig,
    RGBDGoalConfig,
)
from vla3d_jax.models.diffusion.vae import AutoencoderKL, VAEConfig
from vla3d_jax.sharding import MeshConfig
from vla3d_jax.train import checkpoint as ckpt_lib
from vla3d_jax.train import diffusion_eval, weights
from vla3d_jax.train.diffusion_presets import (
    config_from_dict,
    point_config,
    rgbd_config,
    vae_config,
)
from vla3d_jax.train.loop import LoopConfig, held_out_eval, train
from vla3d_jax.train.optimizer import OptimizerConfig, make_optimizer
from vla3d_jax.train.pretrain import compute_dtype, load_dataset_tokenizer

KINDS = ("vae", "rgbd", "point")
PRESETS = ("debug", "small")
GOAL_FAMILIES = ("image_goal", "pcd_goal")
# LoRA targets by kind: attention projections (UNet: self and cross), the text conditioner's too.
LORA_TARGETS = {
    "rgbd": (r"unet/.*attn[12]/to_(q|k|v|out)$", r"text/blocks/\d+/attn/to_(q|k|v|out)$"),
    "point": (r"net/blocks/\d+/attn/(q|k|v|out)$", r"text/blocks/\d+/attn/to_(q|k|v|out)$"),
}
# Leaves kept from the loader: view 0 of the first scene and of the goal, the prompt, masks.
_KEEP = ("rgb", "depth", "K", "cam2world", "goal_rgb", "goal_depth", "prompt_ids", "prompt_mask",
         "has_goal", "scene_valid")  # fmt: skip


@dataclasses.dataclass(frozen=True)
class DiffusionConfig:
    """Training of the goal diffusion models (and of their autoencoder)."""

    kind: str = "vae"  # "vae" (autoencoder, first), "rgbd" (RGB-D goal model) or "point"
    data: tuple[str, ...] = ("data/calvin",)  # generated dataset directories (mixed by sqrt size)
    workdir: str = "runs/diffusion_vae"  # checkpoints, metrics.jsonl, tensorboard/
    model: str = "small"  # architecture preset: "debug" or "small"
    vae_workdir: str = ""  # rgbd: the trained autoencoder run (kind "vae"), frozen here
    init_from: str = ""  # start from this run's weights (same kind and preset); "" = fresh
    lora_rank: int = 0  # > 0: train only LoRA adapters of this rank on `init_from`'s weights
    lora_alpha: float = 0.0  # LoRA scale numerator (alpha / rank); 0 = rank (scale 1)
    lora_targets: tuple[str, ...] = ()  # layer path regexes; () = LORA_TARGETS[kind]
    dtype: str = "auto"  # compute dtype: "auto" = bfloat16 on accelerators, float32 on CPU
    diffusion: GoalDiffusion = GoalDiffusion()  # what is diffused, prediction, loss, sampling
    num_points: int = 0  # point: points per cloud (0: the preset's)
    table_margin: float = 0.01  # point: metres above the table top still counted as table
    vae_kl_weight: float = 1e-6  # vae: KL weight per image element (LDM's)
    loader: LoaderConfig = LoaderConfig(
        batch_size=64, max_prompt_tokens=64, max_scenes=1, families=GOAL_FAMILIES, read_threads=16
    )
    optimizer: OptimizerConfig = OptimizerConfig(
        peak_lr=2e-4, init_lr=1e-6, warmup_steps=200, total_steps=4000, end_lr=1e-5,
        weight_decay=0.01, grad_clip_norm=1.0,
    )  # fmt: skip
    loop: LoopConfig = LoopConfig(num_steps=4000, log_every=50, eval_every=1000)
    eval_batches: int = 4  # held-out (val split) batches per evaluation; 0 = no evaluation
    eval_steps: int = 50  # DDIM steps of the held-out samples
    eval_guidance: tuple[float, ...] = ()  # () the model's default; (text,) or (image, text)
    mesh: MeshConfig = MeshConfig()
    resume: bool = False  # continue the run in `workdir`
    overwrite: bool = False  # start over in an existing `workdir`

    def __post_init__(self):
        def need(ok: bool, message: str) -> None:
            if not ok:
                raise ValueError(f"DiffusionConfig.{message}")

        need(self.kind in KINDS, f"kind must be one of {KINDS}, got {self.kind!r}")
        need(self.model in PRESETS, f"model must be one of {PRESETS}, got {self.model!r}")
        need(bool(self.data), "data must name at least one dataset directory")
        need(not (self.resume and self.overwrite), "resume and overwrite exclude each other")
        need(self.lora_rank >= 0, f"lora_rank must be >= 0, got {self.lora_rank}")
        need(self.lora_alpha >= 0, f"lora_alpha must be >= 0, got {self.lora_alpha}")
        if self.lora_rank:
            need(self.kind != "vae", "lora_rank: LoRA is for the goal models (rgbd, point)")
            need(bool(self.init_from), "lora_rank > 0 adapts trained weights: set init_from")
        need(
            self.kind != "rgbd" or bool(self.vae_workdir or self.init_from),
            "vae_workdir must name a trained autoencoder run (kind 'vae') for kind 'rgbd'",
        )
        need(self.num_points >= 0, f"num_points must be >= 0, got {self.num_points}")
        need(self.eval_batches >= 0, f"eval_batches must be >= 0, got {self.eval_batches}")
        need(self.eval_steps >= 1, f"eval_steps must be >= 1, got {self.eval_steps}")
        need(len(self.eval_guidance) <= 2, f"eval_guidance takes <= 2 values: {self.eval_guidance}")
        need(self.loader.goal_fields, "loader.goal_fields must be True (goal frames are the data)")
        need(
            bool(set(self.loader.families) & set(GOAL_FAMILIES)),
            f"loader.families must include {GOAL_FAMILIES} (the samples that carry goals), "
            f"got {self.loader.families}",
        )


# ------------------------------------------------------------------------------ data and losses


class TrimmedLoader:
    """A loader iterator keeping only what the diffusion models read (view 0 of the first scene
    and of the goal, the prompt, the masks), so less crosses to the device; same state API."""

    def __init__(self, loader: Loader):
        self.loader = loader

    def __iter__(self) -> "TrimmedLoader":
        return self

    def __next__(self) -> dict[str, Any]:
        return trim_batch(next(self.loader))

    def get_state(self):
        return self.loader.get_state()

    def set_state(self, state) -> None:
        self.loader.set_state(state)

    def close(self) -> None:
        self.loader.close()


def trim_batch(batch: dict[str, Any]) -> dict[str, Any]:
    out = {k: batch[k] for k in _KEEP if k in batch}
    for k in ("rgb", "depth", "K", "cam2world"):
        out[k] = out[k][:, :1, :1]
    for k in ("goal_rgb", "goal_depth"):
        out[k] = out[k][:, :1]
    out["scene_valid"] = out["scene_valid"][:, :1]
    return out


def vae_loss_fn(kl_weight: float) -> Callable:
    """Loss of the autoencoder on the initial and goal RGB and depth images (view 0): L1
    reconstruction plus `kl_weight` x KL per image element; images of missing frames masked."""

    def loss_fn(model: AutoencoderKL, batch, rng):
        images, weight, is_depth = diffusion_eval.vae_images(model.cfg, batch)
        recon, posterior = model(images, rng)
        l1 = jnp.mean(jnp.abs(recon - images), axis=(1, 2, 3))
        total = jnp.maximum(jnp.sum(weight), 1.0)
        rec = jnp.sum(l1 * weight) / total
        kl = jnp.sum(posterior.kl() * weight) / total
        loss = rec + kl_weight * kl / images[0].size
        rgb_w = weight * (1 - is_depth)
        mse = jnp.mean(jnp.square(jnp.clip(recon, -1, 1) - images), axis=(1, 2, 3)) / 4.0
        psnr = -10.0 * jnp.log10(jnp.maximum(mse, 1e-10))
        return loss, {
            "recon": rec,
            "kl": kl,
            "psnr_rgb": jnp.sum(psnr * rgb_w) / jnp.maximum(jnp.sum(rgb_w), 1.0),
        }

    return loss_fn


def goal_loss_fn(model, batch, rng):
    """The goal models' training loss under their own text conditioning."""
    cond, cond_mask = model.text_condition(batch)
    return model.denoising_loss(batch, rng, cond, cond_mask)


class HeldOut:
    """A fresh iterable over the first `eval_batches` validation batches each call (trimmed);
    the split repeats, so one smaller than a batch still fills one."""

    def __init__(self, cfg: DiffusionConfig, tokenizer):
        self.cfg, self.tokenizer = cfg, tokenizer

    def __call__(self):
        loader_cfg = dataclasses.replace(self.cfg.loader, num_epochs=None, seed=0, workers=0)
        loader = Loader(self.cfg.data, "val", loader_cfg, self.tokenizer)
        for _, batch in zip(range(self.cfg.eval_batches), loader, strict=False):
            yield trim_batch(batch)


# ------------------------------------------------------------------------------ weights


def trainable_mask(kind: str, lora_rank: int) -> Callable[[Any], Any]:
    """Bool per parameter leaf: LoRA adapters only with a rank, else all but the frozen VAE."""

    def mask(params):
        def trains(path, _):
            names = weights.param_names(path)
            if lora_rank:
                return weights.is_adapter(names)
            return not (kind == "rgbd" and names[:1] == ("vae",))

        return jax.tree_util.tree_map_with_path(trains, params)

    return mask


def load_into(params: Any, source: dict, where: str, only: tuple[str, ...] = ()) -> Any:
    """`params` (an nnx.State of abstract or concrete leaves on their shardings) with every
    leaf under `only` (all if empty) replaced by the same-path array of the pure dict
    `source`; LoRA wrappers' `base` level is looked through and adapters keep their init. A
    missing or misshapen leaf names `where`."""
    flat = weights.flatten(source)

    def leaf(path, x):
        names = weights.param_names(path)
        if weights.is_adapter(names) or (only and names[: len(only)] != only):
            return x
        key = weights.base_key(names)
        if key not in flat:
            raise ValueError(f"{where}: no parameter {'/'.join(key)} (another preset or kind?)")
        return weights.placed_like(flat[key], x, where, key)

    return jax.tree_util.tree_map_with_path(leaf, params)


def _run_assets(workdir: str | Path, field: str, step: int | None = None) -> dict[str, Any]:
    directory = Path(workdir) / "checkpoints"
    if not directory.is_dir():
        raise FileNotFoundError(
            f"DiffusionConfig.{field}={str(workdir)!r}: no checkpoints/ there; train that run first"
        )
    try:
        assets = ckpt_lib.restore_assets(directory, step)
    except FileNotFoundError as err:
        raise FileNotFoundError(f"DiffusionConfig.{field}={str(workdir)!r}: {err}") from None
    if "kind" not in assets or "model_config" not in assets:
        raise ValueError(f"DiffusionConfig.{field}={str(workdir)!r} is not a diffusion-stage run")
    return assets


def latent_scale(vae: AutoencoderKL, batches) -> float:
    """1 / std of the autoencoder's unscaled posterior means over `batches` (RGB and depth of the
    initial and goal images), as Stable Diffusion chose its 0.18215."""
    graphdef, state = nnx.split(vae)

    @jax.jit
    def moments(state, batch):
        model = nnx.merge(graphdef, state)
        images, weight, _ = diffusion_eval.vae_images(model.cfg, batch)
        z = model.encode(images).mean
        w = weight[:, None, None, None] * jnp.ones_like(z)
        return jnp.stack([jnp.sum(w), jnp.sum(z * w), jnp.sum(z * z * w)])

    total = sum(np.asarray(moments(state, b), np.float64) for b in batches)
    n, s, ss = total
    std = float(np.sqrt(max(ss / n - (s / n) ** 2, 1e-12)))
    return 1.0 / std


# ------------------------------------------------------------------------------ the stage


def build(cfg: DiffusionConfig, tokenizer, info: dict) -> tuple[Any, dict, Callable | None]:
    """(model config, extra assets, init_params) of a run: presets sized for the dataset (the
    frozen autoencoder and its latent scale for rgbd), or the base run's config with
    `init_from`, or the run's own on resume; `init_params` loads the weights it starts from."""
    if cfg.resume and (Path(cfg.workdir) / "checkpoints").is_dir():
        try:
            own = _run_assets(cfg.workdir, "workdir")
        except FileNotFoundError:
            own = None  # no step saved yet: start as a fresh run would
        if own is not None:  # the model exactly as the run built it (e.g. its latent scale)
            mcfg = config_from_dict(_MODEL_CONFIGS[own["kind"]], own["model_config"])
            return mcfg, {"sources": own.get("sources", {})}, None
    dtype = compute_dtype(cfg.dtype)
    image_size = tuple(info["features"]["image_size"])
    if cfg.init_from:
        base = _run_assets(cfg.init_from, "init_from")
        if base["kind"] != cfg.kind:
            raise ValueError(
                f"DiffusionConfig.init_from={cfg.init_from!r} is a {base['kind']!r} run, this "
                f"run is {cfg.kind!r}"
            )
        # The base run's architecture exactly (its sizes, its latent scale).
        mcfg = config_from_dict(_MODEL_CONFIGS[cfg.kind], base["model_config"])
        source = ckpt_lib.restore_params_only(Path(cfg.init_from) / "checkpoints")
        where, only, extra = f"init_from={cfg.init_from}", (), {"init_from": cfg.init_from}
    elif cfg.kind == "vae":
        return vae_config(cfg.model, image_size, dtype), {"sources": {}}, None
    elif cfg.kind == "point":
        mcfg = point_config(cfg, info, image_size, tokenizer.vocab_size, dtype)
        return mcfg, {"sources": {}}, None
    else:
        vae_model, vae_assets = model_from_checkpoint(cfg.vae_workdir, field="vae_workdir")
        if vae_assets["kind"] != "vae":
            raise ValueError(
                f"DiffusionConfig.vae_workdir={cfg.vae_workdir!r} is a {vae_assets['kind']!r} "
                "run, not an autoencoder ('vae') run"
            )
        began = time.perf_counter()
        with Loader(cfg.data, "train", cfg.loader, tokenizer) as loader:
            scale = latent_scale(vae_model, [trim_batch(next(loader)) for _ in range(4)])
        print(
            f"latent scale {scale:.4f} from 4 training batches through the autoencoder "
            f"({time.perf_counter() - began:.1f} s, its encoder's compile included)"
        )
        vae = dataclasses.replace(vae_model.cfg, scaling_factor=scale, dtype=dtype)
        mcfg = rgbd_config(cfg, vae, image_size, tokenizer.vocab_size, dtype)
        source = {"vae": ckpt_lib.restore_params_only(Path(cfg.vae_workdir) / "checkpoints")}
        where, only = f"vae_workdir={cfg.vae_workdir}", ("vae",)
        extra = {"vae_workdir": cfg.vae_workdir, "latent_scale": scale}

    def init_params(params):
        return load_into(params, source, f"DiffusionConfig.{where}", only)

    return mcfg, {"sources": extra}, init_params


def _create(kind: str, mcfg, lora_rank: int, lora_alpha: float, targets, rngs: nnx.Rngs):
    model = mcfg.create(rngs)
    if lora_rank:
        targets = tuple(targets) or LORA_TARGETS[kind]
        lora.apply(model, targets, lora_rank, lora_alpha or float(lora_rank), rngs)
    return model


def run_diffusion(cfg: DiffusionConfig) -> dict[str, float]:
    """Train (or resume) the configured model; return the final metrics (with `eval/`)."""
    infos = [dataset_info(d) for d in cfg.data]
    tokenizer = load_dataset_tokenizer(cfg.data[0])
    for d in cfg.data[1:]:
        if load_dataset_tokenizer(d).to_bytes() != tokenizer.to_bytes():
            raise ValueError(f"{d}: its tokenizer differs from {cfg.data[0]}'s; datasets trained "
                             "together must share one")  # fmt: skip
    mcfg, extra, init_params = build(cfg, tokenizer, infos[0])
    mesh = sharding.make_mesh(cfg.mesh)
    targets = cfg.lora_targets or LORA_TARGETS.get(cfg.kind, ())

    def model_fn(rngs: nnx.Rngs):
        return _create(cfg.kind, mcfg, cfg.lora_rank, cfg.lora_alpha, targets, rngs)

    optimizer = make_optimizer(cfg.optimizer, trainable_mask(cfg.kind, cfg.lora_rank))
    loss_fn = vae_loss_fn(cfg.vae_kl_weight) if cfg.kind == "vae" else goal_loss_fn
    eval_loss = diffusion_eval.eval_loss_fn(cfg.kind, cfg.eval_steps, cfg.eval_guidance or None)
    eval_fn = None
    if cfg.eval_batches:
        eval_fn = held_out_eval(
            eval_loss, HeldOut(cfg, tokenizer), mesh, quick_compile=cfg.loop.quick_compile
        )
    assets = {
        "kind": cfg.kind,
        "config": json.loads(json.dumps(dataclasses.asdict(cfg))),
        "model_config": json.loads(json.dumps(dataclasses.asdict(mcfg))),
        "lora": {"rank": cfg.lora_rank, "alpha": cfg.lora_alpha, "targets": list(targets)},
        "tokenizer": ckpt_lib.encode_bytes(tokenizer.to_bytes()),
        "dataset_features": infos[0]["features"],
        **extra,
    }
    train_iter = TrimmedLoader(Loader(cfg.data, "train", cfg.loader, tokenizer))
    return train(
        cfg.loop,
        cfg.workdir,
        model_fn=model_fn,
        optimizer=optimizer,
        loss_fn=loss_fn,
        train_iter=train_iter,
        mesh=mesh,
        assets=assets,
        eval_fn=eval_fn,
        mesh_cfg=cfg.mesh,
        resume=cfg.resume,
        overwrite=cfg.overwrite,
        init_params=init_params,
    )


_MODEL_CONFIGS = {"vae": VAEConfig, "rgbd": RGBDGoalConfig, "point": PointGoalConfig}


def model_from_checkpoint(
    workdir: str | Path, step: int | None = None, *, field: str = "workdir"
) -> tuple[Any, dict[str, Any]]:
    """(model, assets) of a diffusion-stage checkpoint: an `AutoencoderKL`, `RGBDGoalModel` or
    `PointGoalModel` (with its LoRA adapters, unmerged, for a LoRA run) holding the restored
    weights as host-backed arrays, and the run's assets (config, model_config, tokenizer, ...)."""
    assets = _run_assets(workdir, field, step)
    kind = assets["kind"]
    mcfg = config_from_dict(_MODEL_CONFIGS[kind], assets["model_config"])
    rank, alpha = assets["lora"]["rank"], assets["lora"]["alpha"]
    targets = tuple(assets["lora"]["targets"])
    abstract = nnx.eval_shape(lambda: _create(kind, mcfg, rank, alpha, targets, nnx.Rngs(0)))
    graphdef, state = nnx.split(abstract)
    params = ckpt_lib.restore_params_only(Path(workdir) / "checkpoints", step)
    state = weights.restored(state, weights.flatten(params), str(workdir))
    return nnx.merge(graphdef, state), assets


__all__ = [
    "DiffusionConfig", "HeldOut", "config_from_dict", "model_from_checkpoint", "point_config",
    "rgbd_config", "run_diffusion", "trim_batch", "vae_config",
]  # fmt: skip
