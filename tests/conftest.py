"""Test set-up: 8 fake CPU devices (so sharding code runs in CI) and the compilation cache.

XLA_FLAGS must be set before JAX initialises its backends, hence at import time here.
"""

import os

os.environ["XLA_FLAGS"] = (
    os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=8"
).strip()
os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402

from vla3d_jax.runtime import enable_compilation_cache  # noqa: E402

enable_compilation_cache()


def pytest_report_header(config):
    return f"jax {jax.__version__}, devices: {jax.device_count()} x {jax.devices()[0].platform}"
