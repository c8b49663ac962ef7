"""Test set-up: 8 fake CPU devices (so sharding code runs in CI) and the compilation cache.

XLA_FLAGS must be set before JAX initialises its backends, hence at import time here.
"""

import fcntl
import os
import shutil
from pathlib import Path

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


def _build_once(tmp_path_factory, name: str, build) -> Path:
    """`build(directory)` once per test session, even under pytest-xdist: in the workers' common
    temporary directory, under a file lock (the other workers wait, then reuse it)."""
    shared = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        shared = shared.parent
    root = shared / name
    with open(shared / f"{name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not (shared / f"{name}.done").exists():
            if root.exists():
                shutil.rmtree(root)  # a build that failed part-way in another worker
            build(root)
            (shared / f"{name}.done").touch()
    return root


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    """(directory, dataset_info) of the tiny generated dataset."""
    from experiments import generate_data
    from vla3d_jax.data.pipeline import dataset_info

    out = _build_once(
        tmp_path_factory,
        "tiny_dataset",
        lambda d: generate_data.main([*TINY_DATA_ARGS, "--out", str(d)]),
    )
    return out, dataset_info(out)


@pytest.fixture(scope="session")
def world_model_runs(tiny_dataset, tmp_path_factory):
    """The whole debug pipeline on the tiny dataset, every stage trained 2 steps
    (`experiments.world_model.debug_pipeline`): the root holding the runs llm/, vae/, rgbd/,
    point/ and align/. Shared by the diffusion, alignment and world-model tests, built once per
    session."""
    from experiments.world_model import debug_pipeline

    return _build_once(
        tmp_path_factory,
        "world_model_runs",
        lambda d: debug_pipeline(d, steps=2, data=tiny_dataset[0], progress=False),
    )


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """Drop in-memory compiled programs after each test module: one process runs the whole suite,
    and MJX programs are large (the persistent cache makes a later recompile a quick load)."""
    yield
    import gc

    jax.clear_caches()
    gc.collect()


# Test files that read `world_model_runs`: one pytest-xdist group, so they run one after another
# on one worker (the one that builds the pipeline) instead of a second worker idling on its lock.
PIPELINE_FILES = ("test_align.py", "test_infer.py", "test_train_diffusion.py")


def pytest_collection_modifyitems(config, items):
    """Under `--dist loadgroup`, every test file is its own group (module fixtures are built
    once, on one worker) except `PIPELINE_FILES`, which share one."""
    for item in items:
        name = item.path.name
        item.add_marker(pytest.mark.xdist_group("world_model" if name in PIPELINE_FILES else name))


def pytest_report_header(config):
    return f"jax {jax.__version__}, devices: {jax.device_count()} x {jax.devices()[0].platform}"
