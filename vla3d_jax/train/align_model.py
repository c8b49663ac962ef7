"""The joint model of the alignment stage: the pretrained 3D-VLA LLM with the projector and the two
goal diffusion models (paper §4.3.2), its loss, and which of its parameters train.

`AlignedVLA` *is* a `VLA` (its encoder, Q-Former and T5 sit at the parameter root, so the VLA's
own methods, `vla.generate` and the `freeze` helpers work on it unchanged) with three more
submodules: `projector`, `rgbd` (an `RGBDGoalModel`) and `point` (a `PointGoalModel`).

The loss of a batch (`align_loss`): the LM loss of every answer in it, plus, for the samples whose
answer is a goal span (`<image> ... </image>` / `<pcd> ... </pcd>`), the denoising loss of the
diffusion model that span names, conditioned either on the projector's reading of the decoder
states over the span ("projector") or on the diffusion model's own text conditioning ("text":
the paper's Instruct-P2P* / Point-E* rows). Trainable (`trainable_mask` + `token_rows`): the
interaction-token rows of `t5/shared` and `t5/lm_head`, the projector, and the LoRA adapters of
the UNet and the point transformer; everything else is frozen by the optimiser.
"""

import dataclasses
from collections.abc import Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import nnx

from vla3d_jax import tokens as tk
from vla3d_jax.models import freeze, lora
from vla3d_jax.models import vla as vla_lib
from vla3d_jax.models.projector import IMAGE, MODALITIES, PCD, ProjectorConfig, goal_span
from vla3d_jax.models.scene_recon import SceneReconConfig
from vla3d_jax.models.t5 import shift_right
from vla3d_jax.train import weights
from vla3d_jax.train.optimizer import Optimizer, OptimizerConfig, make_optimizer

CONDITIONS = ("projector", "text")
# Default LoRA targets: every attention projection of the UNet's transformers; the point
# transformer's attention projections and the layer that reads its conditioning tokens.
UNET_LORA_TARGETS = (r"attn[12]/to_(q|k|v|out)$",)
POINT_LORA_TARGETS = (r"attn/(q|k|v|out)$", r"cond_proj$")
_LLM_PARTS = ("encoder", "qformer", "t5")


@dataclasses.dataclass(frozen=True)
class LossWeights:
    """Weights of the three terms of the alignment loss."""

    lm: float = 1.0  # LLM token cross-entropy (all families)
    rgbd: float = 1.0  # RGB-D goal denoising loss (image_goal samples)
    point: float = 1.0  # point-cloud goal denoising loss (pcd_goal samples)

    def __post_init__(self):
        for field in ("lm", "rgbd", "point"):
            if not getattr(self, field) >= 0:
                raise ValueError(f"LossWeights.{field} must be >= 0, got {getattr(self, field)}")


class AlignedVLA(vla_lib.VLA):
    """The VLA model plus `projector`, `rgbd` and `point` (see the module docstring)."""

    def __init__(
        self,
        cfg: vla_lib.VLAConfig,
        projector: ProjectorConfig,
        rgbd: nnx.Module,
        point: nnx.Module,
        *,
        rngs: nnx.Rngs,
    ):
        super().__init__(cfg, rngs=rngs)
        out_dims = {"image": int(rgbd.cond_dim), "pcd": int(point.cond_dim)}
        self.projector = projector.create(cfg.t5.d_model, out_dims, rngs=rngs)
        self.rgbd = rgbd
        self.point = point

    def goal_model(self, modality: str) -> nnx.Module:
        return {"image": self.rgbd, "pcd": self.point}[modality]


def goal_token_ids(cfg: vla_lib.VLAConfig) -> tuple[tuple[int, int], tuple[int, int]]:
    """Ids of (`<image>`, `<pcd>`) and of (`</image>`, `</pcd>`)."""
    names = tk.special_tokens()

    def of(token: str) -> int:
        return cfg.first_special_id + names.index(token)

    return (of(tk.IMAGE_START), of(tk.PCD_START)), (of(tk.IMAGE_END), of(tk.PCD_END))


def answer_states(
    model: vla_lib.VLA, batch: Mapping[str, Any], answer_ids: jax.Array, rng: jax.Array | None
) -> tuple[jax.Array, jax.Array]:
    """Teacher-forced decoder of `answer_ids` [B, La]: logits [B, La, V] and the state of each
    answer token [B, La, D] (the decoder's last-layer output, before `lm_head`, right after it
    has read that token: position t + 1 of the shifted-right pass, zeros for the last token)."""
    k_enc, k_dec = (None, None) if rng is None else tuple(jax.random.split(rng))
    enc_out, enc_mask = model.encode(batch, k_enc)
    dec_ids = shift_right(jnp.asarray(answer_ids), model.cfg.t5.decoder_start_id)
    rngs = None if k_dec is None else nnx.Rngs(dropout=k_dec)
    hidden = model.t5.decode_hidden(dec_ids, enc_out, enc_mask, rngs=rngs)
    states = jnp.concatenate([hidden[:, 1:], jnp.zeros_like(hidden[:, :1])], axis=1)
    return model.t5.logits(hidden), states


def goal_conditions(
    model: AlignedVLA,
    batch: Mapping[str, Any],
    answer_ids: jax.Array,
    answer_valid: jax.Array,
    states: jax.Array,
    condition: str,
) -> tuple[dict[str, tuple[jax.Array, jax.Array]], jax.Array]:
    """The conditioning of each diffusion model and the modality of each row.

    answer_valid: [B, La] real answer tokens (EOS excluded). Returns ({"image": (cond, mask),
    "pcd": (cond, mask)} for every row, modality [B] int32 from `projector.goal_span`)."""
    if condition not in CONDITIONS:
        raise ValueError(f"condition must be one of {CONDITIONS}, got {condition!r}")
    opens, closes = goal_token_ids(model.cfg)
    span, modality = goal_span(answer_ids, answer_valid, opens, closes)
    if condition == "text":
        conds = {m: model.goal_model(m).text_condition(batch) for m in MODALITIES}
        return conds, modality
    embeddings = model.t5.embed(answer_ids) if model.projector.cfg.use_embeddings else None
    encoded = model.projector.encode(states, span, embeddings)
    return {m: model.projector.head(encoded, m) for m in MODALITIES}, modality


def align_loss(
    model: AlignedVLA,
    batch: Mapping[str, Any],
    rng: jax.Array | None,
    *,
    condition: str = "projector",
    weights: LossWeights = LossWeights(),
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """`loss_fn(model, batch, rng)` of the alignment stage (see the module docstring).

    Metrics: the LM's (`lm_loss`, accuracy and per-family losses), `rgbd_loss` / `point_loss`,
    the goal samples of each kind in the batch (`rgbd_samples`, `point_samples`) and each
    diffusion model's own metrics prefixed `rgbd_` / `point_`."""
    if rng is None:
        k_lm, k_rgbd, k_point = None, jax.random.key(0), jax.random.key(1)
    else:
        k_lm, k_rgbd, k_point = jax.random.split(rng, 3)
    ids, mask = batch["answer_ids"], batch["answer_mask"]
    logits, states = answer_states(model, batch, ids, k_lm)
    lm_loss, metrics = vla_lib.token_metrics(logits, ids, mask, batch["family"])
    valid = mask & (ids != model.cfg.t5.eos_id)
    conds, modality = goal_conditions(model, batch, ids, valid, states, condition)
    has_goal = jnp.asarray(batch["has_goal"], bool)
    total = weights.lm * lm_loss
    out = {"lm_loss": lm_loss, **metrics}
    for name, modality_id, key, weight in (
        ("rgbd", IMAGE, k_rgbd, weights.rgbd),
        ("point", PCD, k_point, weights.point),
    ):
        goal = model.goal_model(MODALITIES[modality_id - 1])
        sample_mask = (modality == modality_id) & has_goal
        cond, cond_mask = conds[MODALITIES[modality_id - 1]]
        loss, dm = goal.denoising_loss(batch, key, cond, cond_mask, sample_mask=sample_mask)
        count = jnp.sum(sample_mask)
        loss = jnp.where(count > 0, loss, 0.0)
        total = total + weight * loss
        out |= {f"{name}_loss": loss, f"{name}_samples": count.astype(jnp.float32)}
        out |= {f"{name}_{k}": v for k, v in dm.items() if jnp.ndim(v) == 0}
    return total, out


def eval_align_loss(model, batch, rng=None, **kw) -> tuple[jax.Array, dict[str, jax.Array]]:
    """`align_loss` without dropout (held-out batches; the diffusion noise keys are fixed)."""
    del rng
    return align_loss(model, batch, None, **kw)


# --------------------------------------------------------------------------- construction


def build(
    vcfg: vla_lib.VLAConfig,
    projector: ProjectorConfig,
    rgbd: Any,
    point: Any,
    rngs: nnx.Rngs,
    *,
    lora_rank: int = 4,
    lora_alpha: float = 4.0,
    unet_targets: Sequence[str] = UNET_LORA_TARGETS,
    point_targets: Sequence[str] = POINT_LORA_TARGETS,
) -> AlignedVLA:
    """The joint model, freshly initialised: the VLA of `vcfg`, a projector, the goal models of
    the configs `rgbd` (`RGBDGoalConfig`) and `point` (`PointGoalConfig`) with LoRA adapters
    (rank 0: none). Load pretrained weights with `load_pretrained`. The LLM's scene
    reconstruction head, a pretraining objective that no part of this stage reads, is left out
    (it would be a frozen head of untrained weights)."""
    vcfg = dataclasses.replace(vcfg, recon=SceneReconConfig())
    rgbd_model, point_model = rgbd.create(rngs), point.create(rngs)
    if lora_rank:
        lora.apply(rgbd_model.unet, tuple(unet_targets), lora_rank, lora_alpha, rngs)
        lora.apply(point_model.net, tuple(point_targets), lora_rank, lora_alpha, rngs)
    return AlignedVLA(vcfg, projector, rgbd_model, point_model, rngs=rngs)


def load_pretrained(
    params: nnx.State,
    llm: Mapping[str, Any],
    rgbd: Mapping[str, Any],
    point: Mapping[str, Any],
    where: Mapping[str, str] | None = None,
) -> nnx.State:
    """`params` (abstract leaves, or a fresh state, on their shardings) with the pretrained
    weights placed on those shardings: `llm` a pretraining checkpoint's pure dict (encoder,
    qformer, t5), `rgbd` / `point` the diffusion checkpoints' (looked up through LoRA wrappers,
    whose adapters keep their init, as does the projector). A missing or misshapen weight
    raises, naming `where[part]` (e.g. its run)."""
    where = dict(where or {})
    missing = [k for k in _LLM_PARTS if k not in llm]
    if missing:
        raise ValueError(f"{where.get('llm', 'llm')}: the LLM params lack {missing}")
    sources = {**{k: ("llm", llm[k]) for k in _LLM_PARTS}, "rgbd": ("rgbd", rgbd),
               "point": ("point", point)}  # fmt: skip
    flat = {}
    for part, (_, tree) in sources.items():
        flat |= weights.flatten({part: tree})

    def leaf(path, x):
        names = weights.param_names(path)
        if names[0] not in sources or weights.is_adapter(names):
            return x
        source = sources[names[0]][0]
        key = names if source == "llm" else weights.base_key(names)
        if key not in flat:
            raise ValueError(
                f"{where.get(source, source)}: no parameter {'/'.join(key)} (another preset?)"
            )
        return weights.placed_like(flat[key], x, where.get(source, source), key)

    return jax.tree_util.tree_map_with_path(leaf, params)


def trainable_mask(params: Any, condition: str = "projector", lora_rank: int = 4) -> Any:
    """Bool per parameter leaf: the embedding tables (whose rows `token_rows` then restricts),
    the projector (with the "projector" condition) and the LoRA adapters (rank > 0)."""
    base = freeze.trainable_mask(params, "embeddings_only_new_tokens")

    def extra(path, _):
        names = weights.param_names(path)
        if names[:1] == ("projector",):
            return condition == "projector"
        return bool(lora_rank) and weights.is_adapter(names)

    more = jax.tree_util.tree_map_with_path(extra, params)
    return jax.tree.map(lambda a, b: bool(a or b), base, more)


def make_align_optimizer(
    cfg: OptimizerConfig, vcfg: vla_lib.VLAConfig, condition: str, lora_rank: int
) -> Optimizer:
    """AdamW on the trainable leaves (`trainable_mask`), then `freeze.keep_token_rows`, so that
    only the interaction-token rows of the embedding tables move."""

    def mask(params):
        return trainable_mask(params, condition, lora_rank)

    base = make_optimizer(cfg, mask)
    tx = optax.chain(base.tx, freeze.keep_token_rows(freeze.new_token_ids(vcfg)))
    return dataclasses.replace(base, tx=tx)
