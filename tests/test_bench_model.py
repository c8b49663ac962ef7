"""The model benchmarks on the debug preset with tiny sizes: smoke runs of `bench_train` and
`bench_infer` (keys and finite positive numbers, not timings), the FLOP counter against the
analytic T5 count, the peak table, config errors, TPU lowering of the benchmarked programs, and
the PyTorch script's clean exit without torch."""

import builtins
import dataclasses
import json
import math
import sys

import jax
import numpy as np
import pytest
from flax import nnx

from vla3d_jax import bench_model as bm
from vla3d_jax.models import t5 as t5_lib
from vla3d_jax.testing import assert_lowers

TINY = dict(preset="debug", prompt_len=8, warmup=1)
TRAIN = bm.TrainBench(batch_size=2, answer_len=8, steps=2, peak_flops=1e12, **TINY)
INFER = bm.InferBench(
    action_units=2, max_len=20, runs=2, throughput_batch=2, num_beams=2, param_dtype="bfloat16",
    **TINY,
)  # fmt: skip


def _positive(x) -> bool:
    return isinstance(x, int | float) and math.isfinite(x) and x > 0


def test_bench_train_smoke(capsys):
    r = bm.bench_train(TRAIN)
    json.dumps(r)  # JSON-able as it is
    assert r["benchmark"] == "train" and r["hardware"]["backend"] == "cpu"
    assert r["config"]["preset"] == "debug" and r["config"]["dtype"] == "float32"
    scene = bm.VLAConfig.debug().num_encoder_tokens  # S * Q = 2 * 4
    assert r["tokens_per_step"] == {"prompt": 16, "scene": 2 * scene, "answer": 16,
                                    "total": 32 + 2 * scene}  # fmt: skip
    for key in ("compile_s", "samples_per_s", "tokens_per_s", "flops_per_step", "flops_per_s",
                "final_loss", "params", "t5_params"):  # fmt: skip
        assert _positive(r[key]), (key, r[key])
    assert set(r["step_s"]) == set(r["dispatch_s"]) == {"mean_s", "p50_s"}
    assert all(_positive(v) for v in [*r["step_s"].values(), *r["dispatch_s"].values()])
    assert r["dispatch_s"]["p50_s"] <= r["step_s"]["p50_s"]  # each call returns before it ends
    assert r["tokens_per_s"] == pytest.approx(r["tokens_per_step"]["total"] / r["step_s"]["mean_s"])
    assert r["t5_params"] < r["params"]  # the encoder and Q-Former come on top
    # The counted program holds the whole model: more than the T5's analytic matmuls.
    assert r["flops_per_step"] > r["t5_analytic_flops_per_step"]["total"] > 0
    # CPU has no peak of its own; the one given is used for both MFUs.
    seconds = r["step_s"]["mean_s"]
    assert r["peak_flops"] == 1e12
    assert r["mfu"] == pytest.approx(r["flops_per_step"] / seconds / 1e12)
    assert r["mfu_t5_analytic"] == pytest.approx(
        r["t5_analytic_flops_per_step"]["total"] / seconds / 1e12
    )
    assert "tokens/s" in capsys.readouterr().out


def test_bench_infer_smoke(capsys):
    r = bm.bench_infer(INFER)
    json.dumps(r)
    assert r["generated_tokens"] == 2 * bm.ACTION_UNIT_TOKENS  # exactly 2 units, then EOS
    assert "params bfloat16" in r["timing"]  # the weights were cast, and decoding still works
    assert set(r["latency_b1"]) == {"generate", "encode", "decode", "beam"}
    for t in r["latency_b1"].values():
        assert _positive(t["mean_s"]) and _positive(t["p50_s"])
    assert _positive(r["throughput"]["samples_per_s"]) and r["throughput"]["batch"] == 2
    assert _positive(r["decode_ms_per_token"])
    assert set(r["compile_s"]) == {"encode_b1", "greedy_b1", "beam2_b1", "encode_b2", "greedy_b2"}
    assert "samples/s" in capsys.readouterr().out


def test_bench_trace_writes_a_perfetto_trace(tmp_path, monkeypatch, capsys):
    from experiments import bench

    out = tmp_path / "infer.json"
    monkeypatch.setattr(
        sys, "argv",
        ["bench", "infer", "--preset", "debug", "--prompt-len", "8", "--warmup", "0",
         "--action-units", "1", "--runs", "1", "--throughput-batch", "1", "--num-beams", "1",
         "--json", str(out), "--trace", str(tmp_path / "trace")],
    )  # fmt: skip
    bench.main()
    assert json.loads(out.read_text())["generated_tokens"] == bm.ACTION_UNIT_TOKENS
    assert list((tmp_path / "trace").glob("plugins/profile/*/perfetto_trace.json.gz"))
    # ... which trace_summary reads back: on CPU the XLA programs run in host threads.
    from experiments import trace_summary

    summary = trace_summary.summarise(str(tmp_path / "trace"), calls=2, process="/host:CPU")
    rows = [row for s in summary.values() for row in s["names"]]
    assert any("decode" in name for name, _, _ in rows)
    assert all(count > 0 and us >= 0 for _, count, us in rows)
    with pytest.raises(ValueError, match="no events of a process matching '/device:'"):
        trace_summary.summarise(str(tmp_path / "trace"))
    trace_summary.main([str(tmp_path / "trace"), "--process", "/host:CPU", "--top", "3"])
    assert "us/call" in capsys.readouterr().out


def test_action_fns_decode_whole_units_and_lower_for_tpu():
    cfg = bm.VLAConfig.debug()
    graphdef, params = nnx.split(cfg.create(nnx.Rngs(0)))
    encode, greedy = bm.make_action_fns(graphdef, cfg, action_units=3, max_len=30)
    batch = bm.infer_batch(cfg, jax.random.key(1), 2, 8)
    out = greedy(params, *encode(params, batch))
    ids = cfg.token_ids()
    for row in np.asarray(out.ids):
        assert row[23] == cfg.t5.eos_id and np.sum(row == ids.act_sep) == 2
        assert np.isin(row[:7], np.concatenate([ids.aloc, ids.arot, ids.gripper])).all()

    abstract = nnx.state(nnx.eval_shape(lambda: cfg.create(nnx.Rngs(0))))
    spec = {k: v for k, v in cfg.inputs_spec(1, 8, 8).items() if k in batch}
    assert_lowers(encode, abstract, spec)
    enc_out = jax.eval_shape(encode, abstract, spec)
    _, beam = bm.make_action_fns(graphdef, cfg, action_units=3, max_len=30, num_beams=3)
    for fn in (greedy, beam):
        assert_lowers(fn, abstract, *enc_out)


def test_train_program_lowers_for_tpu():
    """The benchmarked step on a 2-device mesh (the T5 part: the whole model's loss and
    gradients are lowered for TPU in test_vla)."""
    prog = bm.train_program(dataclasses.replace(TRAIN, part="t5", devices=2))
    assert prog.batch["embeds"].shape == (2, 8 + prog.model.num_encoder_tokens, 32)
    assert prog.batch["embeds"].sharding.mesh.size == 2
    assert_lowers(prog.step, prog.state, prog.batch, prog.rng)


def test_counted_flops_match_the_analytic_t5_count():
    """On a T5 whose matmuls dominate, XLA's count of a forward + backward pass is the analytic
    6*N*tokens + attention count to within a few percent."""
    cfg = t5_lib.T5Config(
        vocab_size=512, d_model=128, d_kv=32, num_heads=4, d_ff=512, num_encoder_layers=1,
        num_decoder_layers=1, dropout_rate=0.0,
    )  # fmt: skip
    graphdef, params = nnx.split(cfg.create(nnx.Rngs(0)))
    b, le, ld = 2, 24, 16
    x = cfg.fake_inputs(jax.random.key(0), b, le, ld)

    def grads(params):
        def loss(p):
            logits = nnx.merge(graphdef, p)(x["input_ids"], x["input_mask"], x["decoder_ids"])
            return t5_lib.loss(logits, x["targets"], x["target_mask"])[0]

        return jax.grad(loss)(params)

    lowered = jax.jit(grads).lower(params)
    counted = bm.counted_flops(lowered)
    # The backend's own analysis of the compiled program (all of it on CPU) agrees here.
    assert bm.counted_flops(lowered.compile()) == pytest.approx(counted, rel=0.05)
    analytic = bm.t5_train_flops(cfg, b, le, ld)
    assert analytic["total"] == analytic["matmul"] + analytic["attention"]
    assert 0.97 < counted / analytic["total"] < 1.1, (counted, analytic)
    with pytest.raises(RuntimeError, match="reports no FLOPs"):
        bm.counted_flops(jax.jit(lambda a: a).lower(np.zeros(3)))


def test_peak_table_and_config_errors():
    assert bm.peak_flops("NVIDIA H100 80GB HBM3") == 989.5e12
    assert bm.peak_flops("NVIDIA H100 PCIe") == 756e12
    assert bm.peak_flops("NVIDIA H200") == 989.5e12
    assert bm.peak_flops("NVIDIA A100-SXM4-80GB") == 312e12
    assert bm.peak_flops("cpu") is None and bm.peak_flops("Some New Chip") is None

    r = bm.TrainBench().resolved()  # CPU: the debug preset and its sizes, float32
    assert (r.preset, r.dtype, r.batch_size, r.prompt_len) == ("debug", "float32", 4, 32)
    assert bm.TrainBench(preset="small", batch_size=8).resolved().prompt_len == 128
    assert not bm.TrainBench().model_config().recon.enabled  # the backbone alone by default
    with_head = bm.TrainBench(recon=bm.SceneReconConfig(weight=1.0)).model_config()
    assert with_head.recon.enabled and with_head.encoder.mode == "3d"
    preset = bm.TrainBench().model_config()
    assert (preset.t5.dropout_rate, preset.qformer.dropout) == (0.1, 0.1)
    no_drop = bm.TrainBench(dropout=0.0).model_config()
    assert (no_drop.t5.dropout_rate, no_drop.qformer.dropout) == (0.0, 0.0)
    with pytest.raises(ValueError, match=r"dropout must be in \[0, 1\) or None, got 1.0"):
        bm.TrainBench(dropout=1.0)
    with pytest.raises(ValueError, match="preset must be one of"):
        bm.TrainBench(preset="large")
    with pytest.raises(ValueError, match="batch_size must be an int >= 1"):
        bm.TrainBench(batch_size=0)
    with pytest.raises(ValueError, match="part must be 'vla' or 't5'"):
        bm.TrainBench(part="qformer")
    with pytest.raises(ValueError, match="cannot hold 8 action units"):
        bm.InferBench(max_len=60)
    with pytest.raises(ValueError, match="param_dtype must name a float dtype, got 'int8'"):
        bm.InferBench(param_dtype="int8")
    with pytest.raises(ValueError, match="devices=99"):
        bm.train_program(dataclasses.replace(TRAIN, devices=99))
    with pytest.raises(ValueError, match="must split over devices=2"):
        bm.train_program(dataclasses.replace(TRAIN, batch_size=3, devices=2))


def test_torch_script_exits_cleanly_without_torch(monkeypatch, tmp_path):
    from experiments import torch_t5_bench

    real_import = builtins.__import__

    def no_torch(name, *args, **kwargs):
        if name.split(".")[0] in ("torch", "transformers"):
            raise ModuleNotFoundError(f"No module named {name!r}")
        return real_import(name, *args, **kwargs)

    for name in ("torch", "transformers"):
        monkeypatch.delitem(sys.modules, name, raising=False)
    monkeypatch.setattr(builtins, "__import__", no_torch)
    out = tmp_path / "torch.json"
    with pytest.raises(SystemExit) as exit_info:
        torch_t5_bench.main(["--preset", "debug", "--json", str(out)])
    assert "not installed" in str(exit_info.value.code)
    assert not out.exists()


def test_torch_script_checks_the_jax_result_before_timing(tmp_path):
    from experiments import torch_t5_bench

    path = tmp_path / "jax.json"
    with pytest.raises(SystemExit, match="no such file"):
        torch_t5_bench.main(["--preset", "debug", "--jax-json", str(path)])
    path.write_text(json.dumps({"benchmark": "infer"}))
    with pytest.raises(SystemExit, match="not a `bench train` result"):
        torch_t5_bench.main(["--preset", "debug", "--jax-json", str(path)])
    sizes = torch_t5_bench.TorchT5Bench(preset="debug").train_bench()
    config = {k: getattr(sizes, k) for k in ("preset", "batch_size", "prompt_len", "answer_len")}
    path.write_text(json.dumps({"benchmark": "train", "config": config | {"batch_size": 999}}))
    with pytest.raises(SystemExit, match="batch_size=999 there"):
        torch_t5_bench.main(["--preset", "debug", "--jax-json", str(path)])


def test_bench_asks_for_egl_only_where_it_is_installed():
    """`import mujoco` fails outright with MUJOCO_GL=egl on a machine without EGL, and the
    benchmark script imports mujoco for every subcommand: it must not set egl there."""
    from experiments import bench

    egl, none = {"EGL": "libEGL.so.1"}.get, {}.get  # find_library stand-ins
    assert bench.gl_backend(egl) == "egl"
    assert bench.gl_backend(egl, display=":0") == "egl"
    assert bench.gl_backend(none, display=":0") is None  # MuJoCo's default, through the display
    assert bench.gl_backend(none) == "disable"
