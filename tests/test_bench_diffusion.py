"""`bench diffusion` on the debug preset with tiny sizes: a smoke run of the point part (train and
sampling, finite positive numbers, not timings) that also checks the JSON saved after each part,
and the PyTorch UNet script's checks of the JAX result it compares with."""

import json
import math

import pytest

from experiments import torch_unet_bench
from vla3d_jax import bench_diffusion as bd


def test_bench_diffusion_saves_each_part_as_it_finishes(tmp_path, capsys):
    out = tmp_path / "sub" / "diffusion.json"
    cfg = bd.DiffusionBench(
        preset="debug", parts=("point",), steps=1, warmup=1, runs=1, sample_batches=(1,),
        sample_steps=2, json=str(out),
    )  # fmt: skip
    result = bd.bench_diffusion(cfg)
    train = result["train"]["point"]
    assert train["batch"] == 4 and train["params"] > 0
    for x in (
        train["images_per_s"],
        train["step_s"]["mean_s"],
        result["sample"]["point"]["1"]["mean_s"],
    ):
        assert math.isfinite(x) and x > 0
    assert math.isfinite(train["final_loss"])
    # The file on disk is the last progress save: everything measured, marked incomplete (the
    # bench command overwrites it with the returned result at the end).
    saved = json.loads(out.read_text())
    assert saved["incomplete"] is True and "incomplete" not in result
    assert saved["sample"]["point"]["1"]["mean_s"] == result["sample"]["point"]["1"]["mean_s"]
    assert "done: train point" in capsys.readouterr().out


def test_torch_unet_script_checks_the_jax_result_first(tmp_path):
    with pytest.raises(SystemExit, match="no such file"):
        torch_unet_bench.jax_unet_result(str(tmp_path / "missing.json"), 4)
    path = tmp_path / "jax.json"
    path.write_text(json.dumps({"benchmark": "train"}))
    with pytest.raises(SystemExit, match="not a `bench diffusion` result"):
        torch_unet_bench.jax_unet_result(str(path), 4)
    path.write_text(json.dumps({"benchmark": "diffusion", "train": {"point": {}}}))
    with pytest.raises(SystemExit, match="no train.unet result"):
        torch_unet_bench.jax_unet_result(str(path), 4)
    path.write_text(json.dumps({"benchmark": "diffusion", "train": {"unet": {"batch": 8}}}))
    with pytest.raises(SystemExit, match="batch 8 there, 4 here"):
        torch_unet_bench.jax_unet_result(str(path), 4)
    unet = {"batch": 4, "images_per_s": 10.0}
    path.write_text(json.dumps({"benchmark": "diffusion", "train": {"unet": unet}}))
    assert torch_unet_bench.jax_unet_result(str(path), 4) == unet
