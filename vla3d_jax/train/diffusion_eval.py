"""Held-out evaluation of the diffusion stage: sampled goals scored against the true goal, each
metric next to the copy-the-initial-state baseline on the same samples, and PNG grids.

- vae: reconstruction of the goal image (view 0): PSNR, SSIM, depth RMSE; the baseline is the
  initial image taken as the goal (what the RGB-D model must beat after decoding).
- rgbd: the sampled goal image and depth against the true goal; baseline: the initial image.
- point: Chamfer-L1 of the sampled goal cloud against the true goal cloud (drawn with the same
  pixel scores, `goal_clouds`), in the paper's normalisation (the unit sphere over start ∪ goal
  of each sample) and in metres; baseline: the initial cloud.

Each `eval_loss_fn` is a loss function for `train.loop.held_out_eval` (per-batch means over the
samples that have a goal); PSNR is capped at 100 dB so identical images do not give inf.
"""

from collections.abc import Callable, Iterable
from typing import Any

import cv2
import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from jax.sharding import Mesh

from vla3d_jax import geometry, sharding
from vla3d_jax.eval import images as image_metrics
from vla3d_jax.eval.points import chamfer_l1
from vla3d_jax.models.diffusion import goal as goal_lib
from vla3d_jax.models.diffusion.vae import depth_to_image, rgb_to_unit
from vla3d_jax.train.loop import held_out_eval
from vla3d_jax.train.state import TrainState

PSNR_CAP = 100.0
# (metric, label, better) rows of the report; the baseline is the same key + "_copy".
ROWS = {
    "vae": [("psnr", "goal reconstruction PSNR dB", "higher"),
            ("ssim", "goal reconstruction SSIM", "higher"),
            ("depth_rmse", "goal reconstruction depth RMSE m", "lower")],
    "rgbd": [("psnr", "goal image PSNR dB", "higher"), ("ssim", "goal image SSIM", "higher"),
             ("depth_rmse", "goal depth RMSE m", "lower")],
    "point": [("chamfer_l1", "goal cloud Chamfer-L1 (unit sphere)", "lower"),
              ("chamfer_l1_m", "goal cloud Chamfer-L1 m", "lower")],
}  # fmt: skip


def vae_images(vae_cfg, batch) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The autoencoder's data: initial and goal RGB and depth of view 0 as images [4B, H, W, 3]
    in [-1, 1], a weight [4B] (0 for a missing frame) and is_depth [4B]."""
    im = goal_lib.goal_images(batch)
    b = im["start_rgb"].shape[0]
    images = jnp.concatenate([
        rgb_to_unit(im["start_rgb"]), rgb_to_unit(im["goal_rgb"]),
        depth_to_image(im["start_depth"], vae_cfg), depth_to_image(im["goal_depth"], vae_cfg),
    ])  # fmt: skip
    start = jnp.asarray(batch["scene_valid"][:, 0], jnp.float32)
    has_goal = jnp.asarray(batch["has_goal"], jnp.float32)
    weight = jnp.concatenate([start, has_goal, start, has_goal])
    is_depth = jnp.repeat(jnp.asarray([0.0, 0.0, 1.0, 1.0]), b)
    return images, weight, is_depth


def _mean(x: jax.Array, valid: jax.Array) -> jax.Array:
    """Mean of x [B] over valid finite entries (NaN when there is none)."""
    ok = valid & jnp.isfinite(x)
    return jnp.sum(jnp.where(ok, x, 0.0)) / jnp.sum(ok)


def image_metrics_vs_copy(rgb, depth, images: dict, valid) -> dict[str, jax.Array]:
    """PSNR, SSIM (rgb [B, H, W, 3] in [0, 1]) and depth RMSE (depth [B, H, W] metres, over pixels
    where both the initial and the goal frame have a return) of a predicted goal and of the
    initial frame as the prediction, against the goal frame."""
    goal = jnp.asarray(images["goal_rgb"], jnp.float32) / 255.0
    start = jnp.asarray(images["start_rgb"], jnp.float32) / 255.0
    returned = jnp.isfinite(images["start_depth"]) & (images["start_depth"] > 0)
    out = {}
    for name, pred_rgb, pred_depth in (("", rgb, depth), ("_copy", start, images["start_depth"])):
        psnr = jnp.minimum(image_metrics.psnr(pred_rgb, goal), PSNR_CAP)
        out[f"psnr{name}"] = _mean(psnr, valid)
        out[f"ssim{name}"] = _mean(image_metrics.ssim(pred_rgb, goal), valid)
        errors = image_metrics.depth_errors(pred_depth, images["goal_depth"], returned)
        out[f"depth_rmse{name}"] = _mean(errors["rmse"], valid)
    return out


def _guidance(kind: str, guidance: tuple[float, ...] | None):
    if not guidance:
        return None
    if kind == "rgbd":
        return tuple(guidance) if len(guidance) == 2 else float(guidance[0])
    if len(guidance) != 1:
        raise ValueError(f"point guidance is one text scale, got {guidance}")
    return float(guidance[0])


def point_metrics_vs_copy(out: dict, valid) -> dict[str, jax.Array]:
    """Chamfer-L1 of the sampled and of the initial cloud against the goal cloud (see module)."""
    pred, start, goal = (out[k][..., :3] for k in ("cloud", "start_cloud", "goal_cloud"))
    pm, gm = out["point_mask"], out["goal_mask"]
    ok = valid & jnp.any(pm, axis=-1) & jnp.any(gm, axis=-1)
    union, union_mask = jnp.concatenate([start, goal], 1), jnp.concatenate([pm, gm], 1)

    def unit(x, mask):
        return geometry.normalize_unit_sphere(x, mask, union, union_mask)[0]

    metrics = {}
    for name, cloud in (("", pred), ("_copy", start)):
        metrics[f"chamfer_l1_m{name}"] = _mean(chamfer_l1(cloud, goal, pm, gm), ok)
        unit_cd = chamfer_l1(unit(cloud, pm), unit(goal, gm), pm, gm)
        metrics[f"chamfer_l1{name}"] = _mean(unit_cd, ok)
    return metrics


def eval_loss_fn(kind: str, steps: int, guidance: tuple[float, ...] | None = None) -> Callable:
    """A `held_out_eval` loss function of a run of `kind`: the denoising (or reconstruction)
    loss plus the sampled goals' metrics and their copy baselines."""
    scale = _guidance(kind, guidance)

    def vae_fn(model, batch, rng):
        del rng
        im = goal_lib.goal_images(batch)
        rgb, depth = model.decode_rgbd(model.encode_rgbd(im["goal_rgb"], im["goal_depth"]))
        images, weight, _ = vae_images(model.cfg, batch)
        recon, _ = model(images)
        l1 = jnp.mean(jnp.abs(recon - images), axis=(1, 2, 3))
        loss = jnp.sum(l1 * weight) / jnp.maximum(jnp.sum(weight), 1.0)
        return loss, image_metrics_vs_copy(rgb, depth, im, jnp.asarray(batch["has_goal"], bool))

    def goal_fn(model, batch, rng):
        k_loss, k_sample = jax.random.split(rng)
        cond, cond_mask = model.text_condition(batch)
        loss, metrics = model.denoising_loss(batch, k_loss, cond, cond_mask)
        out = model.sample(batch, k_sample, cond, cond_mask, steps=steps, guidance=scale)
        valid = jnp.asarray(batch["has_goal"], bool)
        if kind == "rgbd":
            im = goal_lib.goal_images(batch)
            return loss, metrics | image_metrics_vs_copy(out["rgb"], out["depth"], im, valid)
        return loss, metrics | point_metrics_vs_copy(out, valid)

    return vae_fn if kind == "vae" else goal_fn


def evaluate(
    model: nnx.Module,
    kind: str,
    batches: Callable[[], Iterable[dict]],
    mesh: Mesh,
    *,
    steps: int,
    guidance: tuple[float, ...] | None = None,
    seed: int = 0,
) -> dict[str, float]:
    """The held-out metrics of a model (e.g. from `model_from_checkpoint`) over the batches
    `batches()` yields, computed exactly as a training run reports them under `eval/`."""
    graphdef, params, rest = nnx.split(model, nnx.Param, ...)
    replicated = sharding.replicated(mesh)

    def put(x):
        return jax.device_put(jnp.asarray(x), replicated)

    zero = put(jnp.zeros((), jnp.int32))
    state = TrainState(
        step=zero,
        params=jax.tree.map(put, params),
        model_state=jax.tree.map(put, rest),
        opt_state=(),
        nonfinite_streak=zero,
        nonfinite_total=zero,
    )
    fn = held_out_eval(eval_loss_fn(kind, steps, guidance), batches, mesh, seed)
    return fn(graphdef, state)


def report_table(kind: str, metrics: dict[str, float], prefix: str = "eval/") -> str:
    """A markdown table of the held-out metrics next to the copy baseline and the gain."""
    lines = ["| metric | model | copy initial | gain |", "|---|---|---|---|"]
    for key, label, better in ROWS[kind]:
        model, copy = metrics.get(prefix + key), metrics.get(prefix + key + "_copy")
        if model is None or copy is None:
            continue
        if key.startswith("psnr"):
            gain = f"{model - copy:+.2f} dB"
        elif better == "lower":
            gain = f"{100 * (copy - model) / copy:+.1f}% lower" if copy else "n/a"
        else:
            gain = f"{model - copy:+.4f}"
        lines.append(f"| {label} | {model:.4f} | {copy:.4f} | {gain} |")
    return "\n".join(lines)


# ------------------------------------------------------------------------------ PNG grids


def _depth_image(depth: np.ndarray, near: float, far: float) -> np.ndarray:
    """Depth [H, W] metres -> grey uint8 [H, W, 3], near white, far (and no return) black."""
    d = np.where(np.isfinite(depth), depth, far)
    grey = np.clip((far - d) / (far - near), 0.0, 1.0)
    return np.repeat((grey * 255).astype(np.uint8)[..., None], 3, axis=-1)


def scatter_image(cloud: np.ndarray, mask: np.ndarray, lo, hi, axes, size: int) -> np.ndarray:
    """Points [N, 6] (xyz metres, rgb [0, 1]) drawn as 2x2 squares on a white canvas, looking
    along the axis not in `axes` = (horizontal, vertical), vertical up; nearer points on top."""
    canvas = np.full((size, size, 3), 255, np.uint8)
    h, v = axes
    depth_axis = ({0, 1, 2} - {h, v}).pop()
    pts = cloud[mask]
    order = np.argsort(pts[:, depth_axis])  # farther (lower) first, nearer drawn over them
    pts = pts[order]
    span = max(hi[h] - lo[h], hi[v] - lo[v])
    col = ((pts[:, h] - lo[h]) / span * (size - 2)).astype(int)
    row = ((1.0 - (pts[:, v] - lo[v]) / span) * (size - 2)).astype(int)
    ok = (col >= 0) & (col < size - 1) & (row >= 0) & (row < size - 1)
    colours = (np.clip(pts[:, 3:], 0, 1) * 255).astype(np.uint8)
    for dr in (0, 1):
        for dc in (0, 1):
            canvas[row[ok] + dr, col[ok] + dc] = colours[ok]
    return canvas


def grid_rows(kind: str, model, batch: dict, rng: jax.Array, steps: int, guidance=None) -> list:
    """Per sample, the panels of its grid row (uint8 [H, W, 3] each): initial, true goal and
    generated goal (rgb then depth; points seen from above then from the side; vae: goal and
    reconstruction)."""
    graphdef, state = nnx.split(model)
    scale = _guidance(kind, guidance)

    @jax.jit
    def run(state, batch, rng):
        m = nnx.merge(graphdef, state)
        if kind == "vae":
            im = goal_lib.goal_images(batch)
            rgb, depth = m.decode_rgbd(m.encode_rgbd(im["goal_rgb"], im["goal_depth"]))
            return {"rgb": rgb, "depth": depth}
        cond, cond_mask = m.text_condition(batch)
        return m.sample(batch, rng, cond, cond_mask, steps=steps, guidance=scale)

    out = jax.tree.map(np.asarray, run(state, batch, rng))
    im = {k: np.asarray(v) for k, v in goal_lib.goal_images(batch).items()}
    rows = []
    for i in range(len(im["start_rgb"])):
        if kind in ("vae", "rgbd"):
            near = model.cfg.depth_near if kind == "vae" else model.cfg.vae.depth_near
            far = model.cfg.depth_far if kind == "vae" else model.cfg.vae.depth_far
            gen = (out["rgb"][i] * 255).round().astype(np.uint8)
            panels = (
                [im["goal_rgb"][i], gen]
                if kind == "vae"
                else [im["start_rgb"][i], im["goal_rgb"][i], gen]
            )
            depths = (
                [im["goal_depth"][i], out["depth"][i]]
                if kind == "vae"
                else [im["start_depth"][i], im["goal_depth"][i], out["depth"][i]]
            )
            panels += [_depth_image(d, near, far) for d in depths]
        else:
            c = model.cfg.clouds
            size = max(im["start_rgb"].shape[1:3])
            clouds = [(out["start_cloud"][i], out["point_mask"][i]),
                      (out["goal_cloud"][i], out["goal_mask"][i]),
                      (out["cloud"][i], out["point_mask"][i])]  # fmt: skip
            panels = [scatter_image(x, m, c.bounds_lo, c.bounds_hi, (1, 0), size)
                      for x, m in clouds]  # fmt: skip
            panels += [scatter_image(x, m, c.bounds_lo, c.bounds_hi, (1, 2), size)
                       for x, m in clouds]  # fmt: skip
        rows.append(panels)
    return rows


def save_grid(rows: list[list[np.ndarray]], path, gap: int = 2, min_side: int = 128) -> np.ndarray:
    """Tile rows of panels (uint8 [H, W, 3]) with white gaps into one PNG at `path`; panels
    smaller than `min_side` are enlarged by pixel repetition. Returns the grid."""
    h = max(p.shape[0] for row in rows for p in row)
    w = max(p.shape[1] for row in rows for p in row)
    zoom = max(1, -(-min_side // max(h, w)))
    h, w = h * zoom, w * zoom
    cols = max(len(row) for row in rows)
    grid = np.full((len(rows) * (h + gap) + gap, cols * (w + gap) + gap, 3), 255, np.uint8)
    for r, row in enumerate(rows):
        for c, panel in enumerate(row):
            panel = np.repeat(np.repeat(panel, zoom, axis=0), zoom, axis=1)
            y, x = gap + r * (h + gap), gap + c * (w + gap)
            grid[y : y + panel.shape[0], x : x + panel.shape[1]] = panel
    if not cv2.imwrite(str(path), cv2.cvtColor(grid, cv2.COLOR_RGB2BGR)):
        raise OSError(f"could not write the PNG grid to {path}")
    return grid


__all__: list[Any] = ["eval_loss_fn", "evaluate", "grid_rows", "report_table", "save_grid"]
