"""Scene reconstruction: an auxiliary objective that makes the scene embeddings carry the scene.

Trained from scratch on the token loss alone, the Q-Former's cross-attention stays near uniform
and the embeddings it hands the LLM hardly depend on the scene, so the LLM learns the answers'
prior instead of reading the scenes (BUILD_NOTES.md, "Why the task caption fails"). BLIP-2
trains its Q-Former with objectives of its own before the LLM stage; here a small head decodes
the embeddings the LLM reads back into a coarse picture of the scene they came from, and its loss
is added to the token loss with weight `SceneReconConfig.weight`.

Cells. "3d": a grid of `bins`^3 cells over the encoder's workspace bounds; each cell predicts
whether any of the scene's tokens (its sampled points) falls in it and, where one does, their mean
colour. "2d": the encoder's pooled token grid of every view, colour only (the 2D baseline sees no
depth). Targets come from the encoder's own tokens (`SceneTokens.points`, `valid`, `colors`), so
the data needs no extra field.

Head. The cells are the queries of one cross-attention layer over the scene's Q embeddings: each
cell's query is the sinusoid of its coordinates (the encoder's position encoding) through a
linear layer, the same for every scene; then a GELU MLP to four outputs (occupancy logit, RGB).

Loss, per scene: balanced binary cross-entropy of the occupancy (occupied and empty cells weigh
half each, whatever their numbers) plus `color_weight` times the squared colour error over the
occupied cells; averaged over the scenes present (`scene_valid`).
"""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx

from vla3d_jax.models.encoder3d import Encoder3DConfig, SceneTokens, position_encoding


@dataclasses.dataclass(frozen=True)
class SceneReconConfig:
    """The reconstruction head and its loss weight; weight 0 builds no head (the default)."""

    weight: float = 0.0  # weight of the reconstruction loss beside the token loss; 0: off
    bins: int = 16  # "3d": cells per axis of the occupancy grid over the encoder's bounds
    width: int = 128  # width of the cell queries and of the head's MLP
    num_heads: int = 4  # heads of the cells' cross-attention (width must divide by it)
    color_weight: float = 1.0  # weight of the colour error beside the occupancy term

    def __post_init__(self):
        if not (math.isfinite(self.weight) and self.weight >= 0):
            raise ValueError(f"SceneReconConfig.weight must be finite and >= 0, got {self.weight}")
        if not (math.isfinite(self.color_weight) and self.color_weight >= 0):
            raise ValueError(
                f"SceneReconConfig.color_weight must be finite and >= 0, got {self.color_weight}"
            )
        for field in ("bins", "width", "num_heads"):
            if getattr(self, field) < 1:
                raise ValueError(
                    f"SceneReconConfig.{field} must be >= 1, got {getattr(self, field)}"
                )
        if self.width % self.num_heads:
            raise ValueError(
                f"SceneReconConfig.width={self.width} must be a multiple of "
                f"num_heads={self.num_heads}"
            )

    @property
    def enabled(self) -> bool:
        return self.weight > 0


def cell_coordinates(cfg: SceneReconConfig, encoder: Encoder3DConfig) -> np.ndarray:
    """[C, 3] coordinates of the cells, in the units the encoder's position encoding reads:
    "3d": cell centres in voxel bins (`encoder.num_voxel_bins` over the bounds), cells ordered
    x-major; "2d": the token grid's (view, row, column), in the encoder's token order."""
    if encoder.mode == "2d":
        gh, gw = encoder.grid_2d
        grid = np.meshgrid(
            np.arange(encoder.num_views), np.arange(gh), np.arange(gw), indexing="ij"
        )
        return np.stack(grid, -1).reshape(-1, 3).astype(np.float32)
    centres = (np.arange(cfg.bins) + 0.5) * (encoder.num_voxel_bins / cfg.bins)
    grid = np.meshgrid(centres, centres, centres, indexing="ij")
    return np.stack(grid, -1).reshape(-1, 3).astype(np.float32)


def targets(
    cfg: SceneReconConfig, encoder: Encoder3DConfig, tokens: SceneTokens
) -> tuple[jax.Array, jax.Array]:
    """The scenes' tokens -> (occupied [B, C] bool, mean colour [B, C, 3] in [0, 1]; 0 where
    empty). "3d": a cell is occupied when a valid token inside the bounds falls in it. "2d":
    every cell is a token and occupied."""
    if encoder.mode == "2d":
        return tokens.valid, tokens.colors
    lo, hi = np.asarray(encoder.bounds.lo), np.asarray(encoder.bounds.hi)
    rel = (tokens.points - lo) / (hi - lo)  # [B, N, 3]
    inside = tokens.valid & jnp.all((rel >= 0) & (rel < 1), axis=-1)
    ijk = jnp.clip(jnp.floor(rel * cfg.bins), 0, cfg.bins - 1).astype(jnp.int32)
    cell = (ijk[..., 0] * cfg.bins + ijk[..., 1]) * cfg.bins + ijk[..., 2]  # [B, N]
    w = inside.astype(jnp.float32)

    def one_scene(cell, w, colors):  # a scatter per scene, vmapped: batch-parallel when sharded
        count = jnp.zeros(cfg.bins**3, jnp.float32).at[cell].add(w)
        color_sum = jnp.zeros((cfg.bins**3, 3), jnp.float32).at[cell].add(colors * w[:, None])
        return count, color_sum

    count, color_sum = jax.vmap(one_scene)(cell, w, tokens.colors)
    return count > 0, color_sum / jnp.maximum(count, 1.0)[..., None]


class SceneRecon(nnx.Module):
    """Scene embeddings [B, Q, D] -> per-cell (occupancy logit, RGB) [B, C, 4].

    Computes in `dtype` (the model's compute dtype; parameters stay float32): its [B, C, width]
    activations are the largest of the model's (4096 cells per scene at the default size)."""

    def __init__(
        self,
        cfg: SceneReconConfig,
        encoder: Encoder3DConfig,
        embed_width: int,
        *,
        rngs,
        dtype: str = "float32",
    ):
        self.cfg, self.encoder_cfg, self.dtype = cfg, encoder, jnp.dtype(dtype)
        w, kw = cfg.width, dict(dtype=self.dtype, rngs=rngs)
        self.cell_in = nnx.Linear(w, w, **kw)
        self.key = nnx.Linear(embed_width, w, **kw)
        self.value = nnx.Linear(embed_width, w, **kw)
        self.attn_out = nnx.Linear(w, w, **kw)
        self.norm = nnx.LayerNorm(w, **kw)
        self.mlp_in = nnx.Linear(w, w, **kw)
        self.mlp_out = nnx.Linear(w, 4, **kw)

    def __call__(self, scenes: jax.Array) -> jax.Array:
        """scenes: [B, Q, D] -> [B, C, 4] float32 (occupancy logit, then RGB logits)."""
        cfg = self.cfg
        coords = cell_coordinates(cfg, self.encoder_cfg)
        cells = self.cell_in(position_encoding(jnp.asarray(coords), cfg.width))  # [C, w]
        scenes = jnp.asarray(scenes, self.dtype)

        def heads(y: jax.Array) -> jax.Array:
            return y.reshape(y.shape[:-1] + (cfg.num_heads, -1))

        q = jnp.broadcast_to(heads(cells), (scenes.shape[0],) + heads(cells).shape)
        k, v = heads(self.key(scenes)), heads(self.value(scenes))
        context = jax.nn.dot_product_attention(q, k, v)  # [B, C, H, w / H]
        x = self.norm(cells + self.attn_out(context.reshape(context.shape[:2] + (-1,))))
        return self.mlp_out(jax.nn.gelu(self.mlp_in(x))).astype(jnp.float32)

    def loss(
        self, scenes: jax.Array, tokens: SceneTokens, scene_valid: jax.Array
    ) -> tuple[jax.Array, dict[str, jax.Array]]:
        """scenes: [..., Q, D] embeddings of the tokens' B scenes (any leading axes of B in all,
        e.g. the model's [B, S]); scene_valid: [...] bool -> (loss, metrics `recon_occupancy`,
        `recon_color`, `recon_iou`: the means over present scenes; `recon_occupancy` and
        `recon_iou` are 0 in "2d" mode, where every cell is occupied)."""
        occupied, color = targets(self.cfg, self.encoder_cfg, tokens)
        out = self(scenes.reshape((-1,) + scenes.shape[-2:]))
        logit, rgb = out[..., 0], jax.nn.sigmoid(out[..., 1:])
        occ = occupied.astype(jnp.float32)
        n_occ = occ.sum(-1)
        color_err = jnp.mean((rgb - color) ** 2, axis=-1)
        color_term = (color_err * occ).sum(-1) / jnp.maximum(n_occ, 1.0)
        if self.encoder_cfg.mode == "2d":
            occ_term = iou = jnp.zeros_like(color_term)
        else:
            per_cell = optax.sigmoid_binary_cross_entropy(logit, occ)
            n_free = (1.0 - occ).sum(-1)
            occ_term = 0.5 * (per_cell * occ).sum(-1) / jnp.maximum(n_occ, 1.0)
            occ_term += 0.5 * (per_cell * (1.0 - occ)).sum(-1) / jnp.maximum(n_free, 1.0)
            pred = logit > 0
            iou = (pred & occupied).sum(-1) / jnp.maximum((pred | occupied).sum(-1), 1)
        w = jnp.reshape(scene_valid, -1).astype(jnp.float32)
        n = jnp.maximum(w.sum(), 1.0)

        def mean(x: jax.Array) -> jax.Array:
            return (x * w).sum() / n

        loss = mean(occ_term + self.cfg.color_weight * color_term)
        metrics = {
            "recon_occupancy": mean(occ_term),
            "recon_color": mean(color_term),
            "recon_iou": mean(iou.astype(jnp.float32)),
        }
        return loss, metrics
