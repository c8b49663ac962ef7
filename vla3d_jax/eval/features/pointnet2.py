"""PointNet++ (single-scale grouping, classification backbone) features for P-FID.

The layout is yanx27's `pointnet2_cls_ssg` as Point-E evaluates P-FID with it: xyz input only,
three set abstractions (512 centroids / radius 0.2 / 32 neighbours, 128 / 0.4 / 64, then one
group of everything), MLP widths scaled by `width_mult` (Point-E uses 2), then fc1-bn1-ReLU and
fc2-bn2. The feature is fc2-bn2's output before its ReLU (256 * width_mult values), as in Point-E.
Each cloud is first centred on its centroid and scaled so its farthest point has norm 1.

Sampling follows the torch code: farthest-point sampling from an initial distance of 1e10 (the
first farthest point on ties), ball query taking the lowest-index neighbours within the radius
and repeating the first to fill. Point-E's evaluation starts the sampling of cloud b in a batch
at point b (`fps_start="batch_index"`); the default starts every cloud at point 0, so a cloud's
features do not depend on its batch position.

Weights: a safetensors file of the torch `state_dict` (for Point-E's checkpoint, the
`model_state_dict` entry), names such as `sa1.mlp_convs.0.weight` ([out, in, 1, 1]),
`sa1.mlp_bns.0.running_mean`, `fc1.weight`, `bn2.running_var`, `fc3.bias`;
`*.num_batches_tracked` is ignored.
"""

import dataclasses
import os
from typing import Any

import jax
import jax.numpy as jnp
from flax import nnx
from jax import lax
from jax.typing import ArrayLike

from vla3d_jax.eval.features import (
    NO_WEIGHTS,
    FeatureMetric,
    derived_layout,
    frechet_metric,
    host_init,
    load_layout,
    pure_apply,
    read_safetensors,
)
from vla3d_jax.geometry import normalize_unit_sphere


@dataclasses.dataclass(frozen=True)
class PointNet2Config:
    """The defaults are Point-E's P-FID network (width_mult 2, ModelNet40 head, 512-d features)."""

    width_mult: float = 2.0  # scales every MLP width; yanx27's original is 1, below 1 for tests
    num_classes: int = 40  # classifier head (ModelNet40); loaded, unused by the features
    npoints: tuple[int, int] = (512, 128)  # centroids of the first two set abstractions
    radii: tuple[float, float] = (0.2, 0.4)  # their ball-query radii (unit-sphere units)
    nsamples: tuple[int, int] = (32, 64)  # neighbours per centroid
    fps_start: str = "first"  # "first" (point 0) or "batch_index" (Point-E: point b for cloud b)
    dtype: str = "float32"  # compute dtype; parameters stay float32

    def __post_init__(self):
        if not self.width_mult > 0:
            raise ValueError(f"width_mult must be > 0, got {self.width_mult}")
        if self.fps_start not in ("first", "batch_index"):
            raise ValueError(f"fps_start must be 'first' or 'batch_index', got {self.fps_start!r}")
        if not (self.npoints[0] >= self.npoints[1] >= self.nsamples[1] and self.nsamples[0] >= 1):
            raise ValueError(f"need npoints[0] >= npoints[1] >= nsamples[1], got {self}")
        jnp.dtype(self.dtype)

    def ch(self, channels: int) -> int:
        return max(1, round(channels * self.width_mult))

    @property
    def feature_dim(self) -> int:
        return self.ch(256)

    @property
    def min_points(self) -> int:
        return max(self.npoints[0], self.nsamples[0])

    def create(self, rngs: nnx.Rngs) -> "PointNet2":
        """Random weights (for tests); real use loads them with `load`."""
        return host_init(lambda: PointNet2(self, rngs=nnx.Rngs(0)), rngs)

    def inputs_spec(self, batch: int, num_points: int = 4096) -> jax.ShapeDtypeStruct:
        """Clouds [B, P, 3] float32, P >= min_points."""
        return jax.ShapeDtypeStruct((batch, num_points, 3), jnp.float32)

    def fake_inputs(self, batch: int, rng: jax.Array, num_points: int = 4096) -> jax.Array:
        return jax.random.normal(rng, self.inputs_spec(batch, num_points).shape)


def farthest_point_sample(xyz: jax.Array, num: int, start: jax.Array) -> jax.Array:
    """xyz: [B, N, 3], start: [B] int -> indices [B, num] (the torch loop, as a scan)."""
    xyz, start = jnp.asarray(xyz, jnp.float32), jnp.asarray(start, jnp.int32)
    rows = jnp.arange(xyz.shape[0])

    def step(carry, _):
        distance, farthest = carry
        d2 = jnp.sum((xyz - xyz[rows, farthest][:, None, :]) ** 2, axis=-1)
        distance = jnp.minimum(distance, d2)
        return (distance, jnp.argmax(distance, axis=-1)), farthest

    init = (jnp.full(xyz.shape[:2], 1e10, xyz.dtype), start)
    return lax.scan(step, init, None, length=num)[1].T


def ball_query(radius: float, num: int, xyz: jax.Array, centres: jax.Array) -> jax.Array:
    """The `num` lowest-index points of xyz [B, N, 3] within `radius` of each centre [B, S, 3]
    -> [B, S, num], short lists filled with their first index (each centre is one of xyz)."""
    xyz, centres = jnp.asarray(xyz, jnp.float32), jnp.asarray(centres, jnp.float32)
    n = xyz.shape[1]
    d2 = jnp.sum((centres[:, :, None, :] - xyz[:, None, :, :]) ** 2, axis=-1)  # [B, S, N]
    idx = jnp.where(d2 > radius**2, n, jnp.arange(n, dtype=jnp.int32))
    idx = -lax.top_k(-idx, num)[0]  # ascending
    return jnp.where(idx == n, idx[..., :1], idx)


def _gather(values: jax.Array, idx: jax.Array) -> jax.Array:
    """values [B, N, C], idx [B, ...] -> [B, ..., C]."""
    return jax.vmap(lambda v, i: v[i])(values, idx)


class SetAbstraction(nnx.Module):
    """Shared MLP (1x1 convs with bias, batch norm, ReLU) over grouped points, max per group."""

    def __init__(self, cin: int, widths: tuple[int, ...], dtype, *, rngs: nnx.Rngs):
        chans = (cin, *widths)
        kw = dict(dtype=dtype, rngs=rngs)
        self.mlp_convs = nnx.List(
            [nnx.Linear(a, b, **kw) for a, b in zip(chans[:-1], widths, strict=True)]
        )
        bn = dict(use_running_average=True, epsilon=1e-5, **kw)
        self.mlp_bns = nnx.List([nnx.BatchNorm(w, **bn) for w in widths])

    def __call__(self, grouped: jax.Array) -> jax.Array:
        """grouped: [B, S, K, C] -> [B, S, widths[-1]]."""
        x = grouped
        for conv, bn in zip(self.mlp_convs, self.mlp_bns, strict=True):
            x = jax.nn.relu(bn(conv(x)))
        return jnp.max(x, axis=2)


class PointNet2(nnx.Module):
    """Clouds [B, P, 3] -> features [B, feature_dim]; `log_probs` gives the classifier output."""

    def __init__(self, cfg: PointNet2Config, *, rngs: nnx.Rngs):
        self.cfg = cfg
        c, dtype = cfg.ch, jnp.dtype(cfg.dtype)
        kw = dict(dtype=dtype, rngs=rngs)
        self.sa1 = SetAbstraction(3, (c(64), c(64), c(128)), dtype, rngs=rngs)
        self.sa2 = SetAbstraction(c(128) + 3, (c(128), c(128), c(256)), dtype, rngs=rngs)
        self.sa3 = SetAbstraction(c(256) + 3, (c(256), c(512), c(1024)), dtype, rngs=rngs)
        bn = dict(use_running_average=True, epsilon=1e-5, **kw)
        self.fc1, self.bn1 = nnx.Linear(c(1024), c(512), **kw), nnx.BatchNorm(c(512), **bn)
        self.fc2, self.bn2 = nnx.Linear(c(512), c(256), **kw), nnx.BatchNorm(c(256), **bn)
        self.fc3 = nnx.Linear(c(256), cfg.num_classes, **kw)

    def _group(self, xyz, points, level):
        num, radius, k = self.cfg.npoints[level], self.cfg.radii[level], self.cfg.nsamples[level]
        b = xyz.shape[0]
        start = jnp.arange(b) % xyz.shape[1] if self.cfg.fps_start == "batch_index" else None
        start = jnp.zeros(b, jnp.int32) if start is None else start.astype(jnp.int32)
        centres = _gather(xyz, farthest_point_sample(xyz, num, start))  # [B, S, 3]
        idx = ball_query(radius, k, xyz, centres)
        grouped = _gather(xyz, idx) - centres[:, :, None, :]  # [B, S, K, 3]
        if points is not None:
            grouped = jnp.concatenate([grouped, _gather(points, idx)], axis=-1)
        return centres, grouped

    def _trunk(self, clouds: jax.Array) -> jax.Array:
        if clouds.ndim != 3 or clouds.shape[-1] != 3 or clouds.shape[1] < self.cfg.min_points:
            raise ValueError(
                f"clouds must be [B, P, 3] with P >= {self.cfg.min_points}, got {clouds.shape}"
            )
        xyz = jnp.asarray(clouds, jnp.float32)
        xyz = normalize_unit_sphere(xyz, jnp.ones(xyz.shape[:2], bool))[0]
        dtype = jnp.dtype(self.cfg.dtype)
        xyz1, grouped = self._group(xyz, None, 0)
        points1 = self.sa1(grouped.astype(dtype))
        xyz2, grouped = self._group(xyz1, points1, 1)
        points2 = self.sa2(grouped.astype(dtype))
        everything = jnp.concatenate([xyz2.astype(dtype), points2], axis=-1)[:, None]
        x = self.sa3(everything)[:, 0]  # [B, 1024 * width_mult]
        return self.bn2(self.fc2(jax.nn.relu(self.bn1(self.fc1(x)))))

    def __call__(self, clouds: jax.Array) -> jax.Array:
        """clouds: [B, P, 3] -> fc2-bn2 features [B, feature_dim] float32 (before the ReLU)."""
        return self._trunk(clouds).astype(jnp.float32)

    def log_probs(self, clouds: jax.Array) -> jax.Array:
        """clouds: [B, P, 3] -> class log-probabilities [B, num_classes] float32."""
        logits = self.fc3(jax.nn.relu(self._trunk(clouds))).astype(jnp.float32)
        return jax.nn.log_softmax(logits, axis=-1)


def layout(model: PointNet2) -> dict[str, tuple[tuple[Any, ...], str]]:
    """torch name -> (our variable path, transform) for every variable of the network."""
    out = derived_layout(model)
    for name, (path, _) in out.items():
        if ".mlp_convs." in name and name.endswith(".weight"):
            out[name] = (path, "conv1x1")  # torch Conv2d 1x1 weights, our dense kernels
    return out


def _ignored(name: str) -> bool:
    return name.endswith(".num_batches_tracked")


def load(weights_path: str | os.PathLike, cfg: PointNet2Config | None = None) -> PointNet2:
    """The network with weights from a safetensors file in `pointnet2_cls_ssg` naming."""
    cfg = cfg or PointNet2Config()
    tensors = read_safetensors(weights_path)
    model = nnx.eval_shape(lambda: PointNet2(cfg, rngs=nnx.Rngs(0)))
    load_layout(
        model, layout(model), tensors, f"PointNet++ weights {str(weights_path)!r}", _ignored
    )
    return model


def p_fid(
    clouds: ArrayLike,
    reference: Any,
    weights_path: str | os.PathLike | None,
    cfg: PointNet2Config | None = None,
    batch_size: int = 32,
) -> FeatureMetric:
    """P-FID of clouds [N, P, 3] against reference clouds or `FeatureStats`."""
    if weights_path is None:
        return FeatureMetric("P-FID", None, f"{NO_WEIGHTS} (a PointNet++ safetensors file)")
    apply, state = pure_apply(load(weights_path, cfg))
    return frechet_metric("P-FID", lambda x: apply(state, x), clouds, reference, batch_size)
