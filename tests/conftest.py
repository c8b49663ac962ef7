"""Test set-up: 8 fake CPU devices (so sharding code runs in CI) and the compilation cache.

XLA_FLAGS must be set before JAX initialises its backends, hence at import time here.
"""

import os

os.environ["XLA_FLAGS"] = (
    os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=8"
).strip()
os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import pytest  # noqa: E402

from vla3d_jax.runtime import enable_compilation_cache  # noqa: E402

enable_compilation_cache()


# A tiny generated dataset (2 playtable tasks, 4 episodes, 32x40 views), made once per session by
# `tiny_dataset` and shared by the data, pretraining and evaluation tests.
TINY_DATA_ARGS = [
    "--config", "generate_debug",
    "--episodes", "4",
    "--episodes-per-shard", "2",
    "--record.tasks", "open_drawer", "turn_on_led",
    "--record.max-steps", "150",
    "--record.frame-every", "15",
    "--record.image-size", "32", "40",
    "--annotate.num-points", "128",
    "--val-fraction", "0.3",
]  # fmt: skip


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    """(directory, dataset_info) of the tiny generated dataset."""
    from experiments import generate_data

    out = tmp_path_factory.mktemp("tiny_dataset") / "data"
    return out, generate_data.main([*TINY_DATA_ARGS, "--out", str(out)])


@pytest.fixture(scope="session")
def world_model_runs(tiny_dataset, tmp_path_factory):
    """The whole debug pipeline on the tiny dataset, every stage trained 2 steps
    (`experiments.world_model.debug_pipeline`): the root holding the runs llm/, vae/, rgbd/,
    point/ and align/. Shared by the alignment and world-model tests, and built once per session
    even under pytest-xdist (in the workers' common temporary directory, under a file lock)."""
    import fcntl

    from experiments.world_model import debug_pipeline

    shared = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        shared = shared.parent
    root = shared / "world_model_runs"
    with open(shared / "world_model_runs.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not (root / "done").exists():
            debug_pipeline(root, steps=2, data=tiny_dataset[0], progress=False)
            (root / "done").touch()
    return root


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """Drop in-memory compiled programs after each test module: one process runs the whole suite,
    and MJX programs are large (the persistent cache makes a later recompile a quick load)."""
    yield
    import gc

    jax.clear_caches()
    gc.collect()


def pytest_report_header(config):
    return f"jax {jax.__version__}, devices: {jax.device_count()} x {jax.devices()[0].platform}"
