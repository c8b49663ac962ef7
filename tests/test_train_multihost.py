"""Two processes on localhost (one CPU device each) train the tiny model on a global batch
sharded over both, through `jax.distributed`; both must end with the parameters of a
single-process run over two devices."""

import os
import socket
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest
from train_tiny import run_steps

from vla3d_jax import sharding

WORKER = Path(__file__).with_name("train_tiny.py")
ROOT = WORKER.parent.parent
TIMEOUT_S = 240


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _launch(tmp_path: Path) -> list[dict[str, np.ndarray]]:
    port = _free_port()
    procs = []
    for pid in range(2):
        env = {
            k: v
            for k, v in os.environ.items()
            if not k.startswith(("JAX_", "XLA_", "SLURM_", "OMPI_", "TPU_"))
        }
        env |= {
            "JAX_PLATFORMS": "cpu",
            "XLA_FLAGS": "--xla_force_host_platform_device_count=1",
            "JAX_COORDINATOR_ADDRESS": f"127.0.0.1:{port}",
            "JAX_NUM_PROCESSES": "2",
            "JAX_PROCESS_ID": str(pid),
            "PYTHONPATH": os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")]).rstrip(":"),
        }
        log = open(tmp_path / f"process_{pid}.log", "w")  # noqa: SIM115 - closed below
        cmd = [sys.executable, str(WORKER), str(tmp_path / "run"), str(tmp_path / f"{pid}.npz")]
        procs.append((subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT), log))
    try:
        for proc, _ in procs:
            proc.wait(timeout=TIMEOUT_S)
    finally:
        for proc, log in procs:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            log.close()
    for pid, (proc, _) in enumerate(procs):
        if proc.returncode != 0:
            text = (tmp_path / f"process_{pid}.log").read_text()[-4000:]
            pytest.fail(f"process {pid} exited with {proc.returncode}:\n{text}")
    return [dict(np.load(tmp_path / f"{pid}.npz", allow_pickle=False)) for pid in range(2)]


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="needs Linux CPU collectives")
@pytest.mark.timeout(TIMEOUT_S + 60)
def test_two_processes_match_a_single_process_run(tmp_path):
    first, second = _launch(tmp_path)
    assert first.keys() == second.keys()
    for key in first:
        np.testing.assert_array_equal(first[key], second[key], err_msg=key)

    mesh = sharding.make_mesh(sharding.MeshConfig(), devices=jax.devices()[:2])
    reference = run_steps(mesh, 3)
    local = {k.removeprefix("local"): v for k, v in first.items() if k.startswith("local")}
    saved = {k.removeprefix("saved"): v for k, v in first.items() if k.startswith("saved")}
    assert local.keys() == reference.keys() == saved.keys() and len(reference) == 4
    for key, want in reference.items():
        np.testing.assert_allclose(local[key], want, rtol=1e-6, atol=1e-7, err_msg=key)
        # The loop, with its checkpoint written by both processes, reached the same point.
        np.testing.assert_array_equal(saved[key], local[key], err_msg=key)
    assert np.isfinite(first["final_loss"])
