"""Named, frozen experiment configs (configs as code) and the command-line helper.

Every entry point takes `--config NAME` from this registry, then field overrides:

    python -m experiments.demo --config demo_debug --num-scenes 16 --mesh.data 2

Each stage registers a full-size config and a `*_debug` variant that runs on a CPU in seconds.
Component configs (workspace bounds, mesh, tokenizer) live beside the code they configure and are
composed here.
"""

import dataclasses
import difflib
import sys
from collections.abc import Sequence
from typing import Any

import tyro

from vla3d_jax.sharding import MeshConfig
from vla3d_jax.tokenizer import TokenizerConfig
from vla3d_jax.tokens import BoxBounds

_REGISTRY: dict[str, Any] = {}


class UnknownConfigError(KeyError):
    """Raised for a config name that is not registered; the message suggests the closest."""

    def __str__(self) -> str:  # KeyError would quote the whole message
        return str(self.args[0])


def register(name: str, cfg: Any) -> Any:
    """Add a frozen dataclass config to the registry under `name` and return it."""
    if not dataclasses.is_dataclass(cfg) or isinstance(cfg, type):
        raise TypeError(f"config {name!r} must be a dataclass instance, got {type(cfg).__name__}")
    if not cfg.__dataclass_params__.frozen:
        raise TypeError(f"config {name!r}: {type(cfg).__name__} must be a frozen dataclass")
    if name in _REGISTRY:
        raise ValueError(f"config {name!r} is already registered")
    _REGISTRY[name] = cfg
    return cfg


def names(kind: type | None = None) -> list[str]:
    """Registered names, all of them or only those whose config is an instance of `kind`."""
    return sorted(n for n, c in _REGISTRY.items() if kind is None or isinstance(c, kind))


def get_config[T](name: str, kind: type[T] | None = None) -> T:
    """The config registered as `name`; an unknown name (or one of the wrong kind) names the
    closest registered ones."""
    choices = names(kind)
    if name not in choices:
        close = difflib.get_close_matches(name, choices, n=3, cutoff=0.4)
        hint = f" Did you mean {' or '.join(map(repr, close))}?" if close else ""
        what = f"{kind.__name__} config" if kind else "config"
        raise UnknownConfigError(
            f"unknown {what} {name!r}.{hint} Registered: {', '.join(choices) or 'none'}."
        )
    return _REGISTRY[name]


def cli[T](kind: type[T], args: Sequence[str] | None = None, default: str | None = None) -> T:
    """Parse `--config NAME [overrides...]` into a config of type `kind`.

    NAME selects a registered config of that type (`default` when absent); the remaining
    arguments override its fields through tyro (`--help` lists them with their comments).
    """
    args = list(sys.argv[1:] if args is None else args)
    name = default
    for i, arg in enumerate(args):
        if arg == "--config" and i + 1 < len(args):
            name = args[i + 1]
            del args[i : i + 2]
            break
        if arg.startswith("--config="):
            name = arg.split("=", 1)[1]
            del args[i]
            break
    if name is None:
        raise SystemExit(f"--config NAME is required; one of: {', '.join(names(kind))}")
    try:
        base = get_config(name, kind)
    except UnknownConfigError as err:
        raise SystemExit(f"error: {err}") from None
    return tyro.cli(kind, default=base, args=args, description=f"{kind.__doc__}\n\n--config {name}")


# --------------------------------------------------------------------------------------------
# Stage configs. Later stages (data generation, pretraining, diffusion, alignment, evaluation)
# add theirs below, each with a `*_debug` variant.


@dataclasses.dataclass(frozen=True)
class DemoConfig:
    """The end-to-end path that exists today: synthetic RGB-D scenes -> fused point clouds ->
    3D boxes -> interaction tokens -> SentencePiece ids -> parsed boxes, scored by 3D IoU."""

    num_scenes: int = 64  # synthetic tabletop scenes, sharded over the mesh's batch axes
    objects_per_scene: int = 3  # boxes per scene, each a grounding target
    height: int = 96  # rendered image rows per view
    width: int = 128  # rendered image columns per view
    num_points: int = 2048  # points per fused scene cloud, by farthest-point sampling
    max_answer_tokens: int = 48  # fixed length of the encoded answers (longer ones are an error)
    seed: int = 0  # scene layout and everything downstream are a function of it
    out_dir: str = "runs/demo"  # results JSON and the trained tokenizer go here
    overwrite: bool = False  # allow writing into an existing out_dir
    workspace: BoxBounds = BoxBounds()  # bounds that <loc> bins quantise
    mesh: MeshConfig = MeshConfig()
    # The demo's corpus is a few hundred short answers: let it decide the vocabulary size.
    tokenizer: TokenizerConfig = TokenizerConfig(hard_vocab_limit=False)

    def __post_init__(self):
        for field in ("num_scenes", "objects_per_scene", "height", "width", "num_points"):
            if getattr(self, field) < 1:
                raise ValueError(f"DemoConfig.{field} must be >= 1, got {getattr(self, field)}")


register("demo", DemoConfig())
register(
    "demo_debug",
    DemoConfig(num_scenes=8, objects_per_scene=2, height=32, width=48, num_points=256),
)


# Data generation (`python -m experiments.generate_data`).
from vla3d_jax.data.annotate import AnnotateConfig  # noqa: E402
from vla3d_jax.data.generate import GenerateConfig  # noqa: E402
from vla3d_jax.data.sim import SIM_ACTION_BOUNDS, SIM_WORKSPACE, RecordConfig  # noqa: E402
from vla3d_jax.data.templates import TemplateConfig  # noqa: E402

register("generate_calvin", GenerateConfig(out="data/calvin"))
register(
    "generate_rlbench",
    GenerateConfig(out="data/rlbench", record=RecordConfig(suite="rlbench", max_steps=300)),
)
register(
    "generate_debug",
    GenerateConfig(
        out="data/debug",
        episodes=8,
        episodes_per_shard=8,
        record=RecordConfig(
            suite="calvin",
            tasks=("open_drawer", "turn_on_led", "move_slider_left", "lift_red_block_table"),
            max_steps=160,
            frame_every=10,
            image_size=(48, 64),
        ),
        annotate=AnnotateConfig(num_points=256, bounds=SIM_WORKSPACE),
        templates=TemplateConfig(
            localization_objects=2,
            action_frames=1,
            action_bounds=SIM_ACTION_BOUNDS,
            box_bounds=SIM_WORKSPACE,
        ),
        val_fraction=0.25,
    ),
)


# LLM pretraining (`python -m experiments.pretrain`).
from vla3d_jax.data.pipeline import LoaderConfig  # noqa: E402
from vla3d_jax.models.scene_recon import SceneReconConfig  # noqa: E402
from vla3d_jax.train.loop import LoopConfig  # noqa: E402
from vla3d_jax.train.optimizer import OptimizerConfig  # noqa: E402
from vla3d_jax.train.pretrain import PretrainConfig  # noqa: E402

# The small runs train the scene reconstruction head beside the token loss: without it the
# from-scratch scene path is ignored by the LLM (BUILD_NOTES.md, "Why the task caption fails").
# The 2D baseline gets its own variant of the head (its views' colours), so the two stay alike.
SMALL_RECON = SceneReconConfig(weight=1.0)
# Each training task caption is read three times per epoch (4.8% of the records, about 13% of
# the samples then): with the head, this recipe took the 3D model's held-out task-caption
# BLEU-4 from 0 to 55 on the 33-task set (BUILD_NOTES.md, "The reconstruction head on the
# 33-task set"). The 3D run's voxel sampler is the one those runs used (8x faster batch-1
# encode; the 2D mode samples no points).
SMALL_LOADER = dataclasses.replace(PretrainConfig().loader, family_repeats=(("task_caption", 3),))
register(
    "pretrain_small",
    PretrainConfig(
        data=("data/calvin",),
        workdir="runs/pretrain_small",
        sampler="voxel",
        recon=SMALL_RECON,
        loader=SMALL_LOADER,
    ),
)
register(
    "pretrain_small_2d",
    PretrainConfig(
        data=("data/calvin",),
        workdir="runs/pretrain_small_2d",
        mode="2d",
        recon=SMALL_RECON,
        loader=SMALL_LOADER,
    ),
)
register(
    "pretrain_debug",
    PretrainConfig(
        data=("data/debug",),
        workdir="runs/pretrain_debug",
        model="debug",
        # The small runs' head, at a debug size, so the debug pipeline (and CI) runs the
        # alignment stage and the world model on an LLM that has one.
        recon=SceneReconConfig(weight=1.0, bins=8, width=32, num_heads=2),
        loader=LoaderConfig(batch_size=8, goal_fields=False, read_threads=1),
        optimizer=OptimizerConfig(peak_lr=3e-3, warmup_steps=5, total_steps=40),
        loop=LoopConfig(
            num_steps=40, log_every=5, eval_every=20, checkpoint_every=20, quick_compile=True
        ),
        eval_batches=2,
    ),
)


# Diffusion training (`python -m experiments.train_diffusion`): the autoencoder first, then the
# RGB-D goal model on it, and the point-cloud goal model. The small configs are sized for about
# four minutes each on one H100 on data/calvin (128x128, 2 views); debug ones for CPU seconds.
from vla3d_jax.train.diffusion import GOAL_FAMILIES, DiffusionConfig  # noqa: E402


def _diffusion_debug(kind: str, **kw) -> DiffusionConfig:
    return DiffusionConfig(
        kind=kind,
        data=("data/debug",),
        workdir=f"runs/diffusion_{kind}_debug",
        model="debug",
        loader=LoaderConfig(
            batch_size=8, max_prompt_tokens=64, max_scenes=1, families=GOAL_FAMILIES,
            read_threads=1,
        ),
        optimizer=OptimizerConfig(peak_lr=2e-3, init_lr=1e-5, warmup_steps=5, total_steps=40,
                                  end_lr=1e-4, weight_decay=0.01, grad_clip_norm=1.0),
        loop=LoopConfig(num_steps=40, log_every=5, eval_every=20, checkpoint_every=20,
                        quick_compile=True),
        eval_batches=1,
        eval_steps=8,
        **kw,
    )  # fmt: skip


def _diffusion_small(kind: str, batch: int, lr: float, steps: int, **kw) -> DiffusionConfig:
    return DiffusionConfig(
        kind=kind,
        data=("data/calvin",),
        workdir=f"runs/diffusion_{kind}_small",
        model="small",
        loader=LoaderConfig(
            batch_size=batch, max_prompt_tokens=64, max_scenes=1, families=GOAL_FAMILIES,
            read_threads=16,
        ),
        optimizer=OptimizerConfig(peak_lr=lr, init_lr=1e-6, warmup_steps=250, total_steps=steps,
                                  end_lr=lr / 20, weight_decay=0.01, grad_clip_norm=1.0),
        loop=LoopConfig(num_steps=steps, log_every=50, eval_every=steps // 4,
                        checkpoint_every=steps // 4),
        eval_batches=4,
        eval_steps=50,
        **kw,
    )  # fmt: skip


register("diffusion_vae_debug", _diffusion_debug("vae"))
register("diffusion_rgbd_debug", _diffusion_debug("rgbd", vae_workdir="runs/diffusion_vae_debug"))
register("diffusion_point_debug", _diffusion_debug("point"))
register("diffusion_vae_small", _diffusion_small("vae", batch=32, lr=4e-4, steps=2500))
register(
    "diffusion_rgbd_small",
    _diffusion_small("rgbd", batch=64, lr=3e-4, steps=4000, vae_workdir="runs/diffusion_vae_small"),
)
register("diffusion_point_small", _diffusion_small("point", batch=64, lr=3e-4, steps=5000))


# Alignment (`python -m experiments.align`): the pretrained LLM, the RGB-D and the point goal
# model joined by the projector. Ablations are fields: `--condition text` (diffusion on its own
# text conditioning), `--goal-boxes none` / `prompt` (boxes out of / also in the goal prompt).
from vla3d_jax.models.projector import ProjectorConfig  # noqa: E402
from vla3d_jax.train.align import AlignConfig  # noqa: E402

ALIGN_FAMILIES = ("image_goal", "pcd_goal", "localization", "key_actions", "goal_key_actions")
register(
    "align_small",
    AlignConfig(
        llm_workdir="runs/pretrain_small",
        rgbd_workdir="runs/diffusion_rgbd_small",
        point_workdir="runs/diffusion_point_small",
        workdir="runs/align_small",
        projector=ProjectorConfig(num_queries=16, width=256, depth=2, num_heads=4),
        lora_rank=8,
        lora_alpha=8.0,
        loader=LoaderConfig(
            batch_size=32, max_prompt_tokens=64, families=ALIGN_FAMILIES, read_threads=16
        ),
        optimizer=OptimizerConfig(
            peak_lr=2e-4,
            init_lr=1e-6,
            warmup_steps=100,
            total_steps=1500,
            end_lr=1e-5,
            grad_clip_norm=1.0,
        ),  # fmt: skip
        loop=LoopConfig(num_steps=1500, log_every=25, eval_every=500, checkpoint_every=500),
    ),
)
register(
    "align_debug",
    AlignConfig(
        llm_workdir="runs/pretrain_debug",
        rgbd_workdir="runs/diffusion_rgbd_debug",
        point_workdir="runs/diffusion_point_debug",
        workdir="runs/align_debug",
        projector=ProjectorConfig(num_queries=4, width=32, depth=1, num_heads=2),
        lora_rank=2,
        lora_alpha=2.0,
        loader=LoaderConfig(
            batch_size=8, max_prompt_tokens=64, families=ALIGN_FAMILIES, read_threads=1
        ),
        optimizer=OptimizerConfig(
            peak_lr=3e-3,
            init_lr=1e-5,
            warmup_steps=2,
            total_steps=20,
            end_lr=1e-4,
            grad_clip_norm=1.0,
        ),  # fmt: skip
        loop=LoopConfig(
            num_steps=20, log_every=5, eval_every=10, checkpoint_every=10, quick_compile=True
        ),
        eval_batches=1,
    ),
)
