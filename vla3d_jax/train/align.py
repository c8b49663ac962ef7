"""The alignment stage (paper §4.3.2): the pretrained LLM learns to write goal spans that, read by
the projector, condition the pretrained RGB-D and point-cloud diffusion models.

    run_align(get_config("align_debug"))

It starts from three checkpoints -- the LLM (`train.pretrain`), the RGB-D and the point goal
model (`train.diffusion`) -- and trains with the generic loop only the interaction-token rows of
the LLM's embedding tables, the projector and LoRA adapters on the diffusion models (see
`train.align_model`). The checkpoint's assets describe the run (its config, the tokenizer, the
LLM's run config and dataset features, the diffusion checkpoints' own assets), so
`model_from_checkpoint` rebuilds the joint model from the alignment run alone.

Ablation switches: `condition` ("projector", or "text": the diffusion models keep their own text
conditioning, the paper's Instruct-P2P* / Point-E* rows) and `goal_boxes` ("stored": boxes inside
the goal span, as generated; "prompt": also in the goal prompt, where inference puts the
localisation step's boxes; "none": no boxes, the paper's "w/o Pred BBox" rows).
"""

import dataclasses
import json
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import nnx

from vla3d_jax import sharding
from vla3d_jax.data.pipeline import Loader, LoaderConfig, dataset_info
from vla3d_jax.data.templates import GOAL_BOXES
from vla3d_jax.models import vla as vla_lib
from vla3d_jax.models.projector import ProjectorConfig
from vla3d_jax.sharding import MeshConfig
from vla3d_jax.tokenizer import Tokenizer
from vla3d_jax.train import align_model, pretrain, weights
from vla3d_jax.train import checkpoint as ckpt_lib
from vla3d_jax.train.align_model import CONDITIONS, LossWeights
from vla3d_jax.train.loop import LoopConfig, held_out_eval, train
from vla3d_jax.train.optimizer import OptimizerConfig


@dataclasses.dataclass(frozen=True)
class AlignConfig:
    """Alignment of the pretrained LLM with the pretrained goal diffusion models."""

    llm_workdir: str = "runs/pretrain_small"  # pretraining run (`experiments.pretrain`)
    rgbd_workdir: str = "runs/diffusion_rgbd_small"  # RGB-D goal model run (diffusion stage)
    point_workdir: str = "runs/diffusion_point_small"  # point goal model run
    data: tuple[str, ...] = ()  # dataset directories; () = those the LLM was pretrained on
    workdir: str = "runs/align"  # checkpoints, metrics.jsonl, tensorboard/
    projector: ProjectorConfig = ProjectorConfig()
    lora_rank: int = 4  # rank of the LoRA adapters on the UNet and point transformer (0: none)
    lora_alpha: float = 4.0  # LoRA scale numerator (update scale = alpha / rank)
    weights: LossWeights = LossWeights()  # LM, RGB-D and point denoising loss weights
    condition: str = "projector"  # diffusion conditioning: "projector" or "text" (ablation)
    goal_boxes: str = "stored"  # boxes of goal samples: "stored", "prompt" or "none" (ablation)
    loader: LoaderConfig = LoaderConfig(batch_size=16, max_prompt_tokens=64)
    optimizer: OptimizerConfig = OptimizerConfig(
        peak_lr=1e-4, warmup_steps=100, total_steps=2000, grad_clip_norm=1.0
    )
    loop: LoopConfig = LoopConfig(num_steps=2000, log_every=25, eval_every=500)
    eval_batches: int = 4  # held-out (val split) batches per evaluation
    mesh: MeshConfig = MeshConfig()
    llm_step: int | None = None  # checkpoint steps to start from (None: the latest)
    rgbd_step: int | None = None
    point_step: int | None = None
    resume: bool = False  # continue the run in `workdir`
    overwrite: bool = False  # start over in an existing `workdir`

    def __post_init__(self):
        if self.condition not in CONDITIONS:
            raise ValueError(
                f"AlignConfig.condition must be one of {CONDITIONS}, got {self.condition!r}"
            )
        if self.goal_boxes not in GOAL_BOXES:
            raise ValueError(
                f"AlignConfig.goal_boxes must be one of {GOAL_BOXES}, got {self.goal_boxes!r}"
            )
        if not isinstance(self.lora_rank, int) or self.lora_rank < 0:
            raise ValueError(f"AlignConfig.lora_rank must be an int >= 0, got {self.lora_rank!r}")
        if self.eval_batches < 1:
            raise ValueError(f"AlignConfig.eval_batches must be >= 1, got {self.eval_batches}")
        if self.resume and self.overwrite:
            raise ValueError("AlignConfig: --resume and --overwrite exclude each other")
        if not self.loader.goal_fields:
            raise ValueError("AlignConfig.loader.goal_fields must be True (goal frames are data)")

    @property
    def loader_config(self) -> LoaderConfig:
        """The loader as the stage runs it: goal fields on, goal boxes as `goal_boxes` says."""
        return dataclasses.replace(self.loader, goal_boxes=self.goal_boxes)


def _checkpoint_dir(field: str, workdir: str) -> Path:
    directory = Path(workdir) / "checkpoints"
    if not directory.is_dir():
        raise FileNotFoundError(
            f"AlignConfig.{field}={workdir!r}: no checkpoints/ directory there; train that stage "
            "first (see the README) or point the field at its run directory"
        )
    return directory


def goal_config(field: str, assets: dict[str, Any], kind: str, where: str):
    """The model config of a diffusion-stage run's assets, checked to be of `kind`."""
    from vla3d_jax.models.diffusion.goal import PointGoalConfig, RGBDGoalConfig
    from vla3d_jax.train.diffusion import config_from_dict

    if "kind" not in assets or "model_config" not in assets:
        raise ValueError(f"AlignConfig.{field}={where!r} is not a diffusion-stage run")
    if assets["kind"] != kind:
        raise ValueError(
            f"AlignConfig.{field}={where!r} is a {assets['kind']!r} run, expected {kind!r} (did "
            "you swap the RGB-D and point runs, or pass the autoencoder run?)"
        )
    if assets.get("lora", {}).get("rank"):
        raise ValueError(
            f"AlignConfig.{field}={where!r} is a LoRA run: merge its adapters into a plain run "
            "first (the alignment stage adds its own adapters)"
        )
    cls = {"rgbd": RGBDGoalConfig, "point": PointGoalConfig}[kind]
    return config_from_dict(cls, assets["model_config"])


class Sources(NamedTuple):
    """What the stage starts from: the three runs' configs, weights (pure dicts) and assets."""

    vcfg: vla_lib.VLAConfig
    tokenizer: Tokenizer
    llm_params: dict[str, Any]
    llm_assets: dict[str, Any]
    rgbd_cfg: Any  # RGBDGoalConfig
    rgbd_params: dict[str, Any]
    rgbd_assets: dict[str, Any]
    point_cfg: Any  # PointGoalConfig
    point_params: dict[str, Any]
    point_assets: dict[str, Any]


def load_sources(cfg: AlignConfig) -> Sources:
    """The three checkpoints, each checked; clear errors name the field that is wrong."""
    _checkpoint_dir("llm_workdir", cfg.llm_workdir)
    try:
        vcfg, tokenizer, llm_params, llm_assets = pretrain.model_from_checkpoint(
            cfg.llm_workdir, cfg.llm_step
        )
    except ValueError as err:
        raise ValueError(f"AlignConfig.llm_workdir={cfg.llm_workdir!r}: {err}") from None
    goals = {}
    for kind, field, step in (("rgbd", "rgbd_workdir", cfg.rgbd_step),
                              ("point", "point_workdir", cfg.point_step)):  # fmt: skip
        workdir = getattr(cfg, field)
        directory = _checkpoint_dir(field, workdir)
        assets = ckpt_lib.restore_assets(directory, step)
        mcfg = goal_config(field, assets, kind, workdir)
        if assets.get("tokenizer") != ckpt_lib.encode_bytes(tokenizer.to_bytes()):
            raise ValueError(
                f"AlignConfig.{field}={workdir!r} was trained with another tokenizer than the "
                f"LLM ({cfg.llm_workdir}): train both stages on one dataset"
            )
        # Only a "text" run feeds its prompts to the goal models' own text conditioning.
        if cfg.condition == "text" and cfg.loader.max_prompt_tokens > mcfg.text.max_len:
            raise ValueError(
                f"AlignConfig.loader.max_prompt_tokens={cfg.loader.max_prompt_tokens} exceeds the "
                f"{field} text conditioner's max_len={mcfg.text.max_len}, which a 'text'-"
                "conditioned run feeds the prompts to"
            )
        goals[kind] = (mcfg, ckpt_lib.restore_params_only(directory, step), assets)
    if cfg.loader.max_scenes != vcfg.max_scenes:
        raise ValueError(
            f"AlignConfig.loader.max_scenes={cfg.loader.max_scenes}, but the LLM was built with "
            f"max_scenes={vcfg.max_scenes}"
        )
    return Sources(vcfg, tokenizer, llm_params, llm_assets, *goals["rgbd"], *goals["point"])


def model_factory(cfg: AlignConfig, vcfg, rgbd_cfg, point_cfg):
    """`model_fn(rngs)` of the loop: the joint model, freshly initialised."""

    def model_fn(rngs: nnx.Rngs) -> align_model.AlignedVLA:
        return align_model.build(
            vcfg, cfg.projector, rgbd_cfg, point_cfg, rngs, lora_rank=cfg.lora_rank,
            lora_alpha=cfg.lora_alpha,
        )  # fmt: skip

    return model_fn


class _HeldOut:
    """A fresh iterable over the first `eval_batches` validation batches each call (the split
    repeats, so one smaller than a batch still fills one)."""

    def __init__(self, cfg: AlignConfig, data: tuple[str, ...], tokenizer: Tokenizer):
        self.cfg, self.data, self.tokenizer = cfg, data, tokenizer

    def __call__(self):
        loader_cfg = dataclasses.replace(self.cfg.loader_config, num_epochs=None, seed=0, workers=0)
        loader = Loader(self.data, "val", loader_cfg, self.tokenizer)
        for _, batch in zip(range(self.cfg.eval_batches), loader, strict=False):
            yield batch


def _loss_fns(cfg: AlignConfig):
    kw = dict(condition=cfg.condition, weights=cfg.weights)

    def loss_fn(model, batch, rng):
        return align_model.align_loss(model, batch, rng, **kw)

    def eval_fn(model, batch, rng=None):
        return align_model.eval_align_loss(model, batch, rng, **kw)

    return loss_fn, eval_fn


def run_align(cfg: AlignConfig) -> dict[str, float]:
    """Train (or resume) the alignment stage; return the final metrics."""
    src = load_sources(cfg)
    data = cfg.data or tuple(src.llm_assets["config"]["data"])
    for d in data:
        other = pretrain.load_dataset_tokenizer(d)
        if other.to_bytes() != src.tokenizer.to_bytes():
            raise ValueError(
                f"{d}: its tokenizer differs from the LLM checkpoint's ({cfg.llm_workdir}); "
                "align on the datasets the LLM was pretrained with"
            )
    infos = [dataset_info(d) for d in data]
    for d, info in zip(data, infos, strict=True):
        if pretrain.dataset_workspace(info) != src.vcfg.encoder.bounds:
            raise ValueError(
                f"{d}: its workspace (templates.box_bounds) differs from the one the LLM "
                f"checkpoint ({cfg.llm_workdir}) was trained on, {src.vcfg.encoder.bounds}"
            )
    mesh = sharding.make_mesh(cfg.mesh)
    optimizer = align_model.make_align_optimizer(
        cfg.optimizer, src.vcfg, cfg.condition, cfg.lora_rank
    )
    loss_fn, eval_loss = _loss_fns(cfg)
    train_iter = Loader(data, "train", cfg.loader_config, src.tokenizer)
    eval_fn = held_out_eval(
        eval_loss, _HeldOut(cfg, data, src.tokenizer), mesh, quick_compile=cfg.loop.quick_compile
    )
    assets = {
        "config": json.loads(json.dumps(dataclasses.asdict(cfg))),
        "data": list(data),
        "tokenizer": ckpt_lib.encode_bytes(src.tokenizer.to_bytes()),
        "llm": {k: src.llm_assets[k] for k in ("config", "dataset_features", "box_bounds")},
        "rgbd": src.rgbd_assets,
        "point": src.point_assets,
        "dataset_statistics": [info["statistics"] for info in infos],
        "dataset_features": infos[0]["features"],
        "dataset_annotate": infos[0]["config"]["annotate"],
        "action_bounds": infos[0]["config"]["templates"]["action_bounds"],
        "box_bounds": infos[0]["config"]["templates"]["box_bounds"],
    }
    where = {"llm": f"AlignConfig.llm_workdir={cfg.llm_workdir}",
             "rgbd": f"AlignConfig.rgbd_workdir={cfg.rgbd_workdir}",
             "point": f"AlignConfig.point_workdir={cfg.point_workdir}"}  # fmt: skip

    def init_params(params):
        return align_model.load_pretrained(
            params, src.llm_params, src.rgbd_params, src.point_params, where
        )

    return train(
        cfg.loop,
        cfg.workdir,
        model_fn=model_factory(cfg, src.vcfg, src.rgbd_cfg, src.point_cfg),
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


def _from_dict(cls: type, values: dict[str, Any]) -> Any:
    """A (nested) frozen config dataclass from its `dataclasses.asdict` form."""
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name not in values:
            continue
        v = values[f.name]
        if dataclasses.is_dataclass(f.type) and isinstance(v, dict):
            v = _from_dict(f.type, v)
        elif isinstance(v, list):
            v = tuple(v)
        kwargs[f.name] = v
    return cls(**kwargs)


class Aligned(NamedTuple):
    """An alignment checkpoint, loaded (see `model_from_checkpoint`)."""

    model: align_model.AlignedVLA
    cfg: AlignConfig
    tokenizer: Tokenizer
    assets: dict[str, Any]


def model_from_checkpoint(workdir: str | Path, step: int | None = None) -> Aligned:
    """The joint model of an alignment run with its trained parameters, its config, tokenizer
    and assets; rebuilt from the run's assets alone (the LLM's run config and dataset features,
    the diffusion runs' model configs), so the source runs need not exist any more."""
    directory = Path(workdir) / "checkpoints"
    if not directory.is_dir():
        raise FileNotFoundError(f"{workdir}: no checkpoints/ directory; not an alignment run")
    assets = ckpt_lib.restore_assets(directory, step)
    if not {"llm", "rgbd", "point"} <= set(assets):
        raise ValueError(f"{workdir}: not an alignment checkpoint (its assets lack llm / rgbd)")
    cfg = _from_dict(AlignConfig, assets["config"])
    tokenizer = Tokenizer.from_bytes(ckpt_lib.decode_bytes(assets["tokenizer"]))
    vcfg = pretrain.run_model_config(assets["llm"], tokenizer)
    rgbd_cfg = goal_config("rgbd_workdir", assets["rgbd"], "rgbd", cfg.rgbd_workdir)
    point_cfg = goal_config("point_workdir", assets["point"], "point", cfg.point_workdir)
    model_fn = model_factory(cfg, vcfg, rgbd_cfg, point_cfg)
    graphdef, state, rest = nnx.split(nnx.eval_shape(lambda: model_fn(nnx.Rngs(0))), nnx.Param, ...)
    flat = weights.flatten(ckpt_lib.restore_params_only(directory, step))
    state = weights.restored(state, flat, str(workdir))
    rest = jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), rest)
    return Aligned(nnx.merge(graphdef, state, rest), cfg, tokenizer, assets)
