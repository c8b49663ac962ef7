"""Point clouds of the point-goal model, made on the device from a loader batch's RGB-D frames.

Why not the dataset's stored clouds: those are farthest-point samples drawn separately from the
start and the goal frame, so point i of one has nothing to do with point i of the other. Here
both clouds are lifted from the same *static* camera (view 0; the loader gives the goal frame
without cameras, so the start frame's camera is used for both), so a pixel is a correspondence:

- a pixel is kept in a cloud when it has a return, lies inside the workspace bounds (the
  dataset's `<loc>` bounds, what its own clouds keep) and is not table: points at or under the
  table top (the bounds' lowest z) plus `table_margin` are removed;
- one uniform score per pixel draws N pixels from the start's kept pixels and N from the goal's
  (the same random indices where both keep a pixel, so the static scene is the same points in
  both clouds and copying the start costs nothing there);
- coordinates are normalised into one fixed sphere, the one around the workspace bounds, which
  holds start ∪ goal of every sample; a per-sample sphere over start ∪ goal would need the goal
  at sampling time, which a world model does not have (the Chamfer metric is still reported in
  the paper's per-sample normalisation, see `train/diffusion_eval.py`). Colours go to [-1, 1].

The training target of start point i (`training_pair`): the goal point at the same pixel when
the goal keeps that pixel; otherwise (the point's object moved away) its image under a semi-
relaxed entropic optimal transport (colour-aware cost) into the goal points that appear where the
start had nothing (or into all goal points if none appears), so a moved object's start points
learn to travel to where it went. What appears with no start point to move there (e.g. the arm
entering the workspace) cannot be generated from this view's initial points; it counts against
the model and the copy baseline alike.
"""

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from vla3d_jax.geometry import depth_to_points
from vla3d_jax.point_sampling import gather_points

_NEG = -1e9  # log-weight of an excluded slot (finite, so no NaN from inf - inf)


@dataclasses.dataclass(frozen=True)
class CloudConfig:
    """How the clouds are lifted, selected, normalised and matched."""

    num_points: int = 1024  # N points per cloud (slots past the kept pixels repeat, masked)
    bounds_lo: tuple[float, float, float] = (-0.5, -0.5, 0.0)  # workspace (the <loc> bounds)
    bounds_hi: tuple[float, float, float] = (0.5, 0.5, 1.0)
    table_margin: float = 0.01  # metres above the table top (bounds_lo z) still counted as table
    match_color_weight: float = 0.5  # weight of the colour distance in the transport cost
    match_eps: tuple[float, float] = (0.1, 1e-4)  # entropic regularisation, annealed start -> end
    # KL penalty on the goal side's marginal (cost units): appearing points that no moved point
    # matches well (another object) may stay uncovered rather than drag points half-way there.
    match_relax: float = 0.05
    match_iters: int = 50  # Sinkhorn iterations

    def __post_init__(self):
        for field in ("bounds_lo", "bounds_hi", "match_eps"):
            object.__setattr__(self, field, tuple(float(v) for v in getattr(self, field)))
        if self.num_points < 1:
            raise ValueError(f"CloudConfig.num_points must be >= 1, got {self.num_points}")
        if len(self.bounds_lo) != 3 or len(self.bounds_hi) != 3:
            raise ValueError("CloudConfig.bounds_lo / bounds_hi must be (x, y, z) triples")
        if not all(lo < hi for lo, hi in zip(self.bounds_lo, self.bounds_hi, strict=True)):
            raise ValueError(
                f"CloudConfig needs bounds_lo < bounds_hi per axis, got {self.bounds_lo}, "
                f"{self.bounds_hi}"
            )
        if self.table_margin < 0 or self.match_color_weight < 0 or self.match_iters < 1:
            raise ValueError(
                "CloudConfig needs table_margin >= 0, match_color_weight >= 0 and match_iters "
                f">= 1, got {self.table_margin}, {self.match_color_weight}, {self.match_iters}"
            )
        if not self.match_relax > 0:
            raise ValueError(f"CloudConfig.match_relax must be > 0, got {self.match_relax}")
        if len(self.match_eps) != 2 or not all(e > 0 for e in self.match_eps):
            raise ValueError(f"CloudConfig.match_eps must be two values > 0, got {self.match_eps}")

    @property
    def center(self) -> tuple[float, ...]:
        return tuple((lo + hi) / 2 for lo, hi in zip(self.bounds_lo, self.bounds_hi, strict=True))

    @property
    def radius(self) -> float:
        """Radius of the normalising sphere: half the diagonal of the workspace bounds."""
        return 0.5 * math.dist(self.bounds_lo, self.bounds_hi)


class Lifted(NamedTuple):
    """Every pixel of one view as a point: xyzrgb [B, P, 6] normalised, and `keep` [B, P]."""

    points: jax.Array
    keep: jax.Array


def start_frame(batch) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """(rgb [B, H, W, 3] uint8, depth [B, H, W], K [B, 3, 3], cam2world [B, 4, 4]) of view 0 of
    the first scene of a loader batch."""
    return (
        batch["rgb"][:, 0, 0],
        batch["depth"][:, 0, 0],
        batch["K"][:, 0, 0],
        batch["cam2world"][:, 0, 0],
    )


def lift(cfg: CloudConfig, rgb, depth, K, cam2world) -> Lifted:
    """Lift a view: rgb [B, H, W, 3] uint8, depth [B, H, W] metres, cameras [B, 3, 3] / [B, 4, 4]
    -> normalised xyzrgb per pixel and which pixels the cloud keeps (see the module docstring)."""
    xyz, valid = depth_to_points(depth, K, cam2world)  # [B, P, 3], [B, P]
    lo, hi = jnp.asarray(cfg.bounds_lo), jnp.asarray(cfg.bounds_hi)
    inside = jnp.all((xyz >= lo) & (xyz <= hi), axis=-1)
    above_table = xyz[..., 2] > cfg.bounds_lo[2] + cfg.table_margin
    keep = valid & inside & above_table
    colors = jnp.asarray(rgb, jnp.float32).reshape(xyz.shape) / 127.5 - 1.0
    xyz = (xyz - jnp.asarray(cfg.center)) / cfg.radius
    return Lifted(jnp.concatenate([xyz, colors], axis=-1), keep)


def to_world(cfg: CloudConfig, cloud: jax.Array) -> jax.Array:
    """Normalised xyzrgb [..., 6] -> xyz in metres and rgb in [0, 1], [..., 6]."""
    xyz = cloud[..., :3] * cfg.radius + jnp.asarray(cfg.center)
    rgb = jnp.clip((cloud[..., 3:] + 1.0) / 2.0, 0.0, 1.0)
    return jnp.concatenate([xyz, rgb], axis=-1)


def select(scores: jax.Array, keep: jax.Array, n: int) -> tuple[jax.Array, jax.Array]:
    """The n kept pixels of highest score: indices [B, n] and valid [B, n]. With fewer than n
    kept pixels the extra slots repeat earlier picks and are invalid (none kept: all invalid)."""
    picks = lax.top_k(jnp.where(keep, scores, -1.0), min(n, scores.shape[-1]))[1]
    count = jnp.minimum(jnp.sum(keep, axis=-1), n)
    slot = jnp.arange(n)
    indices = jnp.take_along_axis(picks, slot % jnp.maximum(count, 1)[:, None], axis=-1)
    return indices, slot[None] < count[:, None]


def pixel_scores(rng: jax.Array, lifted: Lifted) -> jax.Array:
    """One uniform score per pixel [B, P], shared by the start and goal selections."""
    return jax.random.uniform(rng, lifted.keep.shape)


def start_cloud(cfg: CloudConfig, batch, rng: jax.Array) -> dict[str, jax.Array]:
    """The initial cloud of a loader batch: "start" [B, N, 6] normalised, "point_mask" [B, N],
    plus the lifted pixels and their scores for `goal_cloud` / `training_pair`."""
    start = lift(cfg, *start_frame(batch))
    scores = pixel_scores(rng, start)
    idx, ok = select(scores, start.keep, cfg.num_points)
    return {
        "start": gather_points(start.points, idx),
        "point_mask": ok,
        "_lifted": start,
        "_scores": scores,
        "_indices": idx,
    }


def goal_cloud(cfg: CloudConfig, batch, start: dict) -> dict[str, jax.Array]:
    """The true goal cloud with the start's pixel scores: "goal" [B, N, 6], "goal_mask" [B, N]
    (all False for samples without a goal), and the lifted goal pixels."""
    _, _, K, cam2world = start_frame(batch)
    goal = lift(cfg, batch["goal_rgb"][:, 0], batch["goal_depth"][:, 0], K, cam2world)
    keep = goal.keep & jnp.asarray(batch["has_goal"], bool)[:, None]
    goal = Lifted(goal.points, keep)
    idx, ok = select(start["_scores"], keep, cfg.num_points)
    return {"goal": gather_points(goal.points, idx), "goal_mask": ok, "_lifted": goal, "_idx": idx}


def transport_targets(
    cfg: CloudConfig, x: jax.Array, x_mask: jax.Array, y: jax.Array, y_mask: jax.Array
) -> jax.Array:
    """Barycentric entropic-OT images of the points x [B, N, 6] (rows where x_mask) in the points
    y [B, M, 6] (columns where y_mask): [B, N, 6]. Uniform masses; every x point is transported,
    the y side's marginal is only encouraged (KL penalty match_relax: semi-relaxed OT), so a
    moved block's points go to where the block appeared even if something else appeared too.

    Cost: squared xyz distance + match_color_weight * squared colour distance. Log-domain
    Sinkhorn with the regularisation annealed geometrically from match_eps[0] to match_eps[1].
    Rows outside x_mask (or samples with no column) hold values that mean nothing.
    """
    w = jnp.asarray([1.0, 1.0, 1.0] + [cfg.match_color_weight] * 3, jnp.float32)
    cost = jnp.sum(w * jnp.square(x[:, :, None, :] - y[:, None, :, :]), axis=-1)  # [B, N, M]

    def log_mass(mask):
        n = jnp.maximum(jnp.sum(mask, axis=-1, keepdims=True), 1)
        return jnp.where(mask, -jnp.log(n.astype(jnp.float32)), _NEG)

    log_a, log_b = log_mass(x_mask), log_mass(y_mask)
    e0, e1 = cfg.match_eps
    eps = e0 * (e1 / e0) ** (jnp.arange(cfg.match_iters) / max(cfg.match_iters - 1, 1))

    def body(carry, e):
        f, g = carry
        f = -e * jax.nn.logsumexp(log_b[:, None, :] + (g[:, None, :] - cost) / e, axis=2)
        relax = cfg.match_relax / (cfg.match_relax + e)
        g = -relax * e * jax.nn.logsumexp(log_a[:, :, None] + (f[:, :, None] - cost) / e, axis=1)
        return (f, g), None

    zeros_f, zeros_g = jnp.zeros(cost.shape[:2]), jnp.zeros((cost.shape[0], cost.shape[2]))
    (_, g), _ = lax.scan(body, (zeros_f, zeros_g), eps)
    weights = jax.nn.softmax(log_b[:, None, :] + (g[:, None, :] - cost) / e1, axis=-1)
    return jnp.einsum("bnm,bmc->bnc", weights, y)


def training_pair(cfg: CloudConfig, batch, rng: jax.Array) -> dict[str, jax.Array]:
    """Start cloud, per-point target and masks of a loader batch (see the module docstring):
    "start", "target" [B, N, 6], "point_mask" [B, N] (slots with a start point and a target),
    "goal", "goal_mask" (the goal cloud itself) and "pinned" [B, N] (target at the same pixel).
    Everything is data: no gradient flows through it."""
    s = start_cloud(cfg, batch, rng)
    g = goal_cloud(cfg, batch, s)
    s_idx, s_ok = s["_indices"], s["point_mask"]
    goal_px, start_px = g["_lifted"], s["_lifted"]
    pinned = s_ok & jnp.take_along_axis(goal_px.keep, s_idx, axis=-1)
    same_pixel = gather_points(goal_px.points, s_idx)
    moved = s_ok & ~pinned
    # Goal slots whose pixel the start did not keep: what appeared.
    appeared = g["goal_mask"] & ~jnp.take_along_axis(start_px.keep, g["_idx"], axis=-1)
    any_appeared = jnp.any(appeared, axis=-1, keepdims=True)
    columns = jnp.where(any_appeared, appeared, g["goal_mask"])
    matched = transport_targets(cfg, s["start"], moved, g["goal"], columns)
    has_goal = jnp.any(g["goal_mask"], axis=-1, keepdims=True)
    out = {
        "start": s["start"],
        "target": jnp.where(pinned[..., None], same_pixel, matched),
        "point_mask": s_ok & (pinned | has_goal),
        "goal": g["goal"],
        "goal_mask": g["goal_mask"],
        "pinned": pinned,
    }
    return jax.tree.map(lax.stop_gradient, out)
