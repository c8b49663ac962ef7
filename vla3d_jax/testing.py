"""Assertions shared by the test suite: portability of jitted entry points.

Every jitted entry point must lower for TPU as well as CPU (and so carry no CUDA-only custom
call). Lowering for TPU needs no TPU: `jit(f).trace(...).lower(lowering_platforms=...)` works on
a CPU-only machine.
"""

from collections.abc import Callable, Sequence
from typing import Any

import jax

_CUDA_ONLY_MARKERS = ("__gpu$", "cu_threefry", "triton", "mosaic_gpu", "cudnn", "cublas")


def assert_lowers(
    fn: Callable[..., Any],
    *args: Any,
    platforms: Sequence[str] = ("cpu", "tpu"),
    static_argnums: int | Sequence[int] = (),
    **kwargs: Any,
) -> dict[str, str]:
    """Assert that `jax.jit(fn)` lowers for each platform in `platforms`; return the StableHLO.

    `fn` may already be jitted. Arguments may be arrays or `jax.ShapeDtypeStruct`s. Fails with
    the platform named if lowering raises, or if the module holds a custom call known to exist on
    CUDA only.
    """
    jitted = fn if hasattr(fn, "trace") else jax.jit(fn, static_argnums=static_argnums)
    traced = jitted.trace(*args, **kwargs)
    texts = {}
    for platform in platforms:
        try:
            lowered = traced.lower(lowering_platforms=(platform,))
        except Exception as err:  # noqa: BLE001 - re-raised with the platform named
            raise AssertionError(
                f"{getattr(fn, '__name__', fn)!r} does not lower for {platform!r}: {err}"
            ) from err
        text = lowered.as_text()
        for marker in _CUDA_ONLY_MARKERS:
            if marker in text and platform != "cuda":
                raise AssertionError(
                    f"{getattr(fn, '__name__', fn)!r} lowered for {platform!r} contains the "
                    f"CUDA-only custom call marker {marker!r}"
                )
        texts[platform] = text
    return texts


def tiny_feature_configs() -> dict[str, Any]:
    """Configs of tiny random Inception-v3, CLIP and PointNet++ networks, for tests of the
    feature-network metrics (FID, CLIP similarity, P-FID) without real weights."""
    from vla3d_jax.eval.features import clip, inception, pointnet2

    return {
        "inception": inception.InceptionConfig(width_scale=1 / 16, image_size=75),
        "clip": clip.CLIPConfig(
            image_size=32,
            patch_size=8,
            vision_width=32,
            vision_layers=2,
            vision_heads=2,
            embed_dim=16,
            context_length=12,
            vocab_size=50,
            text_width=24,
            text_layers=2,
            text_heads=2,
        ),
        "pointnet": pointnet2.PointNet2Config(
            width_mult=1 / 8, npoints=(32, 8), nsamples=(8, 8), num_classes=5
        ),
    }


def write_tiny_feature_weights(directory: Any) -> dict[str, Any]:
    """Safetensors files (in the torch naming each loader reads) of the `tiny_feature_configs`
    networks, seeded 0, written into `directory`: {"inception" | "clip" | "pointnet": path}."""
    from pathlib import Path

    from flax import nnx

    from vla3d_jax.eval import features
    from vla3d_jax.eval.features import clip, inception, pointnet2

    layouts = {"inception": inception.layout, "clip": clip.layout, "pointnet": pointnet2.layout}
    paths = {}
    for name, cfg in tiny_feature_configs().items():
        model = cfg.create(nnx.Rngs(0))
        paths[name] = Path(directory) / f"{name}.safetensors"
        features.save_safetensors(features.export_layout(model, layouts[name](model)), paths[name])
    return paths
