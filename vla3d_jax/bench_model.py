"""Training and inference benchmarks of the 3D-VLA model, run as `bench train` / `bench infer`
by `experiments/bench.py`: train step time, tokens/s, FLOPs counted from the compiled program,
MFU and peak memory; action-generation latency at batch 1 and throughput at a large batch.

Inputs are a fixed `VLAConfig.fake_batch` (shapes of the generated datasets), resident on the
device, so the numbers measure the model, not the input pipeline. Each benchmark prints a table
and returns JSON-able results with the hardware they ran on. Compile times are lower + compile;
with the persistent compilation cache warm they are cache loads.
"""

import dataclasses
import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from vla3d_jax import runtime, sharding
from vla3d_jax.models import decoding
from vla3d_jax.models import t5 as t5_lib
from vla3d_jax.models import vla as vla_lib
from vla3d_jax.models.scene_recon import SceneReconConfig
from vla3d_jax.models.vla import VLAConfig
from vla3d_jax.train import state as state_lib
from vla3d_jax.train import step as step_lib
from vla3d_jax.train.optimizer import make_optimizer
from vla3d_jax.train.pretrain import PretrainConfig, compute_dtype

# Dense bfloat16 peak FLOP/s per device, matched in order against `device_kind` (so the more
# specific names come first). MFU is reported against these; other devices need `peak_flops`.
PEAK_BF16_FLOPS = (
    ("H100 PCIe", 756e12),
    ("H100 NVL", 835.5e12),
    ("H100", 989.5e12),  # SXM
    ("H200 NVL", 835.5e12),
    ("H200", 989.5e12),
    ("A100", 312e12),
)
PRESETS = ("auto", "debug", "small")
# Per preset: batch, prompt and answer tokens, views, image rows and columns. "small" matches
# the generated datasets (2 views of 128x128, the loader's 128 prompt and 96 answer tokens).
SIZES = {
    "debug": dict(batch_size=4, prompt_len=32, answer_len=24, views=1, height=32, width=32),
    "small": dict(batch_size=32, prompt_len=128, answer_len=96, views=2, height=128, width=128),
}
# Fields that must be positive ints where a config has them (None: the preset's value).
_POSITIVE = (
    "vocab_size prompt_len views height width batch_size answer_len steps devices action_units "
    "max_len runs throughput_batch num_beams"
).split()
ACTION_UNIT_TOKENS = 8  # <aloc>x3 <arot>x3 <gripper> and the <ACT_SEP> (or EOS) after it


hardware = runtime.hardware  # re-exported: every benchmark reports the same fields


def peak_flops(device_kind: str) -> float | None:
    """Dense bf16 peak FLOP/s of a known accelerator from its `device_kind` (e.g. "NVIDIA H100
    80GB HBM3"), else None (CPUs and devices not in PEAK_BF16_FLOPS)."""
    return next((peak for name, peak in PEAK_BF16_FLOPS if name in device_kind), None)


@dataclasses.dataclass(frozen=True)
class ModelBench:
    """The model and input sizes both benchmarks share; None takes the preset's value (SIZES)."""

    preset: str = "auto"  # VLAConfig preset: "debug", "small", or "auto" (debug on CPU)
    dtype: str = "auto"  # compute dtype: "auto" = bfloat16 on accelerators, float32 on CPU
    vocab_size: int | None = None  # None: the preset's vocabulary (special tokens at its end)
    prompt_len: int | None = None  # prompt token ids per sample (scene tokens come on top)
    views: int | None = None  # camera views per scene
    height: int | None = None  # image rows per view
    width: int | None = None  # image columns per view
    sampler: str | None = None  # the 3D encoder's point sampler, "fps" or "voxel"; None: preset's
    warmup: int = 3  # untimed calls after the compile
    seed: int = 0
    json: str | None = None  # write the results here
    trace: str | None = None  # write a profiler trace of the run here (experiments.trace_summary)

    def __post_init__(self):
        name = type(self).__name__
        if self.preset not in PRESETS:
            raise ValueError(f"{name}.preset must be one of {PRESETS}, got {self.preset!r}")
        for field in _POSITIVE:
            value = getattr(self, field, None)
            if value is not None and (not isinstance(value, int) or value < 1):
                raise ValueError(f"{name}.{field} must be an int >= 1 or None, got {value!r}")
        if not isinstance(self.warmup, int) or self.warmup < 0:
            raise ValueError(f"{name}.warmup must be an int >= 0, got {self.warmup!r}")

    def resolved(self) -> "ModelBench":
        """This config with the preset ("auto" -> debug on CPU, else small), the dtype and every
        None size filled in."""
        preset = self.preset
        if preset == "auto":
            preset = "debug" if jax.default_backend() == "cpu" else "small"
        sizes = {k: v for k, v in SIZES[preset].items() if hasattr(self, k)}
        filled = {k: v if getattr(self, k) is None else getattr(self, k) for k, v in sizes.items()}
        return dataclasses.replace(self, preset=preset, dtype=compute_dtype(self.dtype), **filled)

    def model_config(self) -> VLAConfig:
        cfg = self.resolved()
        make = getattr(VLAConfig, cfg.preset)
        vocab = {} if cfg.vocab_size is None else {"vocab_size": cfg.vocab_size}
        vcfg = make(
            num_views=cfg.views, height=cfg.height, width=cfg.width, dtype=cfg.dtype, **vocab
        )
        return vcfg if cfg.sampler is None else vcfg.with_encoder(sampler=cfg.sampler)


@dataclasses.dataclass(frozen=True)
class TrainBench(ModelBench):
    """Training throughput: step time, tokens/s, counted FLOPs, MFU, peak memory, compile time."""

    part: str = "vla"  # "vla": the whole model; "t5": the T5 alone on random encoder embeddings
    batch_size: int | None = None  # samples per step
    answer_len: int | None = None  # answer token ids per sample
    steps: int = 20  # timed train steps
    devices: int = 1  # devices of the (data-parallel) mesh; FLOPs and MFU are per device
    peak_flops: float | None = None  # per-device peak FLOP/s for MFU; None: PEAK_BF16_FLOPS
    # The scene reconstruction head beside the token loss ("vla" part); `--recon.weight 1` times
    # the step as `pretrain_small` trains it. Off by default: the backbone alone.
    recon: SceneReconConfig = SceneReconConfig()
    # Dropout rate of the T5 and the Q-Former; None: the preset's (0.1). `--dropout 0` times the
    # step without the random masks, to tell what they cost.
    dropout: float | None = None

    def __post_init__(self):
        super().__post_init__()
        if self.dropout is not None and not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"TrainBench.dropout must be in [0, 1) or None, got {self.dropout}")
        if self.part not in ("vla", "t5"):
            raise ValueError(f"TrainBench.part must be 'vla' or 't5', got {self.part!r}")
        if self.peak_flops is not None and not self.peak_flops > 0:
            raise ValueError(f"TrainBench.peak_flops must be > 0 or None, got {self.peak_flops}")

    def model_config(self) -> VLAConfig:
        vcfg = dataclasses.replace(super().model_config(), recon=self.recon)
        if self.dropout is None:
            return vcfg
        return dataclasses.replace(
            vcfg,
            t5=dataclasses.replace(vcfg.t5, dropout_rate=self.dropout),
            qformer=dataclasses.replace(vcfg.qformer, dropout=self.dropout),
        )


@dataclasses.dataclass(frozen=True)
class InferBench(ModelBench):
    """Action generation: batch-1 latency (greedy, encode and decode apart, and beam search) and
    large-batch throughput, constrained to `action_units` whole action units."""

    action_units: int = 8  # action units the answer must hold (one key-action sequence)
    # Decoding budget, at least action_units * 8 tokens; None: exactly that, as the policies
    # decode (`infer`, `export.policy`).
    max_len: int | None = None
    runs: int = 20  # timed calls per measurement
    throughput_batch: int = 256  # samples per call for the throughput row
    num_beams: int = 3  # beams of the beam-search latency row (1: skip it)
    param_dtype: str = "float32"  # weights cast to this for inference ("bfloat16": half the reads)

    def __post_init__(self):
        super().__post_init__()
        try:
            floating = jnp.issubdtype(jnp.dtype(self.param_dtype), jnp.floating)
        except TypeError:
            floating = False
        if not floating:
            raise ValueError(
                f"InferBench.param_dtype must name a float dtype, got {self.param_dtype!r}"
            )
        need = self.action_units * ACTION_UNIT_TOKENS
        if self.max_len is not None and self.max_len < need:
            raise ValueError(
                f"InferBench.max_len={self.max_len} cannot hold {self.action_units} action units "
                f"({need} tokens with separators and EOS)"
            )


# ------------------------------------------------------------------------------ FLOP counts


def counted_flops(program: Any) -> float:
    """FLOPs of one call of a program (per device) from XLA's cost analysis. Pass the lowered
    program (`jax.jit(f).lower(...)`): it still holds every dot and convolution, of the forward
    and the backward pass, of all the model's parts. A compiled program's analysis is the
    backend's, and on GPU it leaves out what runs as library calls (cuBLAS GEMMs)."""
    analysis = program.cost_analysis()
    if isinstance(analysis, list | tuple):  # older JAX: one dict per program
        analysis = analysis[0] if analysis else {}
    flops = (analysis or {}).get("flops")
    if flops is None or not flops > 0:
        raise RuntimeError(f"XLA's cost analysis reports no FLOPs for this program: {analysis}")
    return float(flops)


def t5_train_flops(t5: t5_lib.T5Config, batch: int, enc_len: int, dec_len: int) -> dict:
    """Analytic training FLOPs of one T5 step (forward + backward = 3x forward, 2 per multiply-
    add): `6 * N * tokens`, each weight matrix counted over the tokens it acts on (cross-attention
    keys and values over the encoder's), plus the attention score and value products."""
    d, inner, ff = t5.d_model, t5.num_heads * t5.d_kv, t5.d_ff
    qkvo, mlp = 4 * d * inner, 3 * d * ff
    le, ld = t5.num_encoder_layers, t5.num_decoder_layers
    weight_tokens = (
        le * (qkvo + mlp) * enc_len
        + ld * (qkvo + 2 * d * inner + mlp) * dec_len  # self-attention, cross q / o, MLP
        + ld * 2 * d * inner * enc_len  # cross-attention keys and values
        + d * t5.vocab_size * dec_len  # lm_head
    )
    pairs = le * enc_len**2 + ld * (dec_len**2 + dec_len * enc_len)  # (query, key) pairs
    matmul, attention = 6 * batch * weight_tokens, 3 * 2 * 2 * batch * pairs * inner
    return {"matmul": float(matmul), "attention": float(attention),
            "total": float(matmul + attention)}  # fmt: skip


# --------------------------------------------------------------------------------- timing


def _timed(fn: Callable[[], Any], warmup: int, runs: int) -> dict[str, float]:
    """Mean and median seconds of `runs` calls of `fn` (results blocked on) after `warmup`."""
    for _ in range(warmup):
        jax.block_until_ready(fn())
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return {"mean_s": float(np.mean(times)), "p50_s": float(np.median(times))}


def _compile(jitted: Any, *args: Any) -> tuple[Any, float]:
    compiled, seconds, _ = _compile_counted(jitted, *args)
    return compiled, seconds


def _compile_counted(jitted: Any, *args: Any) -> tuple[Any, float, float]:
    """The compiled program, the seconds lowering and compiling took, and the FLOPs counted on
    the lowered program (`counted_flops`)."""
    t0 = time.perf_counter()
    lowered = jitted.lower(*args)
    compiled = lowered.compile()
    seconds = time.perf_counter() - t0
    return compiled, seconds, counted_flops(lowered)


def _peak_memory(device: jax.Device) -> int | None:
    stats = device.memory_stats() if hasattr(device, "memory_stats") else None
    return (
        None if not stats or "peak_bytes_in_use" not in stats else int(stats["peak_bytes_in_use"])
    )


def _fmt(x: float | None, spec: str) -> str:
    return "n/a" if x is None else format(x, spec)


def load_result(path: str, benchmark: str) -> dict[str, Any]:
    """A `bench <benchmark> --json` result, read for a side-by-side script's `--jax-json`; exits
    naming the file when it is missing or holds another benchmark."""
    if not Path(path).is_file():
        raise SystemExit(
            f"--jax-json {path}: no such file (write it with `bench {benchmark} --json`)"
        )
    result = json.loads(Path(path).read_text())
    if result.get("benchmark") != benchmark:
        raise SystemExit(f"--jax-json {path}: not a `bench {benchmark}` result")
    return result


def _print_table(rows: list[tuple[str, str]]) -> None:
    width = max(len(name) for name, _ in rows)
    for name, value in rows:
        print(f"{name:<{width}}  {value}")


# -------------------------------------------------------------------------------- training


def _t5_loss_fn(model: t5_lib.T5, batch: dict, rng: jax.Array) -> tuple[jax.Array, dict]:
    """Teacher-forced T5 loss on given encoder embeddings (the PyTorch side-by-side's task)."""
    rngs = nnx.Rngs(dropout=rng)
    enc = model.encode(batch["embeds"], batch["input_mask"], rngs=rngs)
    logits = model.decode(batch["decoder_ids"], enc, batch["input_mask"], rngs=rngs)
    loss, accuracy = t5_lib.loss(logits, batch["targets"], batch["target_mask"])
    return loss, {"accuracy": accuracy}


def _t5_batch(t5: t5_lib.T5Config, rng: jax.Array, batch: int, enc_len: int, dec_len: int):
    """Random embeddings [B, Le, D] float32 with `T5Config.fake_inputs`' masks and targets."""
    k_emb, k_ids = jax.random.split(rng)
    out = {k: np.asarray(v) for k, v in t5.fake_inputs(k_ids, batch, enc_len, dec_len).items()}
    del out["input_ids"]
    out["embeds"] = np.asarray(jax.random.normal(k_emb, (batch, enc_len, t5.d_model)))
    return out


@dataclasses.dataclass(frozen=True)
class TrainProgram:
    """A jitted train step and what it runs on, as `bench_train` times it."""

    step: step_lib.TrainStep  # the jitted train step (state donated)
    state: state_lib.TrainState  # on the mesh
    batch: dict[str, jax.Array]  # the fixed batch, sharded over the mesh
    rng: jax.Array  # base key of the steps
    model: VLAConfig
    tokens: dict[str, int]  # positions per step: prompt, scene (S * Q), answer, total


def train_program(cfg: TrainBench) -> TrainProgram:
    """Model, optimiser (the pretraining stage's) and jitted train step of a resolved config on
    a data-parallel mesh of the first `cfg.devices` devices, with a fixed fake batch."""
    cfg = cfg.resolved()
    if cfg.devices > jax.device_count():
        raise ValueError(f"TrainBench.devices={cfg.devices}, but {jax.device_count()} exist")
    if cfg.batch_size % cfg.devices:
        raise ValueError(
            f"TrainBench.batch_size={cfg.batch_size} must split over devices={cfg.devices}"
        )
    vcfg = cfg.model_config()
    mesh = sharding.make_mesh(sharding.MeshConfig(), jax.devices()[: cfg.devices])
    k_init, k_data, k_step = jax.random.split(jax.random.key(cfg.seed), 3)
    b, lp, la, scene = cfg.batch_size, cfg.prompt_len, cfg.answer_len, vcfg.num_encoder_tokens
    if cfg.part == "vla":
        model_fn, loss_fn = vcfg.create, vla_lib.loss_fn
        batch = vcfg.fake_batch(k_data, b, lp, la)
        vla_lib.check_batch(vcfg, batch)
    else:
        model_fn, loss_fn = vcfg.t5.create, _t5_loss_fn
        batch = _t5_batch(vcfg.t5, k_data, b, lp + scene, la)
    optimizer = make_optimizer(PretrainConfig().optimizer)
    graphdef, state = state_lib.create(model_fn, optimizer, mesh, k_init)
    step = step_lib.jit_train_step(
        step_lib.make_train_step(graphdef, optimizer, loss_fn),
        state_lib.state_shardings(state),
        mesh,
    )
    tokens = {"prompt": b * lp, "scene": b * scene, "answer": b * la}
    tokens["total"] = sum(tokens.values())
    return TrainProgram(step, state, sharding.shard_batch(batch, mesh), k_step, vcfg, tokens)


def bench_train(cfg: TrainBench) -> dict[str, Any]:
    """Time `cfg.steps` train steps after the compile and `cfg.warmup` steps; print a table and
    return the results (FLOPs, MFU and memory are per device)."""
    cfg = cfg.resolved()
    t0 = time.perf_counter()
    prog = train_program(cfg)
    print(f"model, optimiser state and batch built in {time.perf_counter() - t0:.1f} s", flush=True)
    # The flat program, as the training loop calls it (see `TrainStep`).
    leaves = prog.step.leaves(prog.state)
    compiled, compile_s, flops = _compile_counted(prog.step.flat, leaves, prog.batch, prog.rng)
    print(f"train step compiled in {compile_s:.1f} s", flush=True)

    dispatch = []  # seconds until each call returns, before its result is ready

    def call():
        nonlocal leaves
        t0 = time.perf_counter()
        leaves, metrics = compiled(leaves, prog.batch, prog.rng)
        dispatch.append(time.perf_counter() - t0)
        return metrics

    step_s = _timed(call, cfg.warmup, cfg.steps)
    timed = dispatch[-cfg.steps :]  # the calls `step_s` timed
    dispatch_s = {"mean_s": float(np.mean(timed)), "p50_s": float(np.median(timed))}
    loss = float(call()["loss"])
    if not np.isfinite(loss):
        raise FloatingPointError(f"bench_train: the loss became {loss} (not finite)")
    device = jax.devices()[0]
    peak = cfg.peak_flops or (None if device.platform == "cpu" else peak_flops(device.device_kind))
    seconds = step_s["mean_s"]
    vcfg, b = prog.model, cfg.batch_size
    analytic = t5_train_flops(vcfg.t5, b, cfg.prompt_len + vcfg.num_encoder_tokens, cfg.answer_len)
    result = {
        "benchmark": "train",
        "config": dataclasses.asdict(cfg),
        "hardware": hardware(),
        "params": t5_lib.num_params(prog.state.params),  # shapes only (its arrays are donated)
        "t5_params": t5_lib.num_params(
            prog.state.params["t5"] if cfg.part == "vla" else prog.state.params
        ),
        "tokens_per_step": prog.tokens,
        "tokens_counted": "prompt + scene (S*Q) + answer positions, padding included",
        "compile_s": compile_s,
        "step_s": step_s,
        # The host's part of a step: the call of the compiled step until it returns (what the
        # training loop logs as step_ms); a step is host-bound when this is near step_s.
        "dispatch_s": dispatch_s,
        "samples_per_s": b / seconds,
        "tokens_per_s": prog.tokens["total"] / seconds,
        "flops_per_step": flops,
        "flops_counted": "XLA cost analysis of the lowered train step (every part, forward and "
        "backward), per device",
        "t5_analytic_flops_per_step": {k: v / cfg.devices for k, v in analytic.items()},
        "flops_per_s": flops / seconds,
        "peak_flops": peak,
        "mfu": None if peak is None else flops / seconds / peak,
        # MFU from the analytic T5 count alone (the encoder, Q-Former and head left out) is the
        # one to compare with PyTorch's T5 step.
        "mfu_t5_analytic": None
        if peak is None
        else analytic["total"] / cfg.devices / seconds / peak,
        "peak_memory_bytes": _peak_memory(device),
        "final_loss": loss,
    }
    mem = result["peak_memory_bytes"]
    _print_table([
        ("model", f"{cfg.preset} ({cfg.part}), {cfg.dtype}, {result['params'] / 1e6:.2f}M params"),
        ("hardware", f"{result['hardware']['device']} x {cfg.devices}"),
        ("batch", f"{b} x (prompt {cfg.prompt_len} + scene {vcfg.num_encoder_tokens} + answer "
                  f"{cfg.answer_len}) tokens"),
        ("compile s", f"{compile_s:.1f}"),
        ("step ms (mean / p50)", f"{seconds * 1e3:.2f} / {step_s['p50_s'] * 1e3:.2f}"),
        ("host dispatch ms (mean / p50)",
         f"{dispatch_s['mean_s'] * 1e3:.2f} / {dispatch_s['p50_s'] * 1e3:.2f}"),
        ("samples/s", f"{result['samples_per_s']:.1f}"),
        ("tokens/s (prompt+scene+answer)", f"{result['tokens_per_s']:.0f}"),
        ("GFLOP/step counted (XLA, lowered)", f"{flops / 1e9:.2f}"),
        ("GFLOP/step T5 analytic 6ND+attn", f"{analytic['total'] / cfg.devices / 1e9:.2f}"),
        ("TFLOP/s", f"{flops / seconds / 1e12:.3f}"),
        ("MFU % (counted FLOPs, bf16 dense peak)",
         _fmt(None if peak is None else 100 * result["mfu"], ".1f")),
        ("MFU % (T5 analytic FLOPs)",
         _fmt(None if peak is None else 100 * result["mfu_t5_analytic"], ".1f")),
        ("peak memory GiB", _fmt(None if mem is None else mem / 2**30, ".2f")),
        ("loss after the steps", f"{loss:.4f}"),
    ])  # fmt: skip
    return result


# ------------------------------------------------------------------------------- inference


def make_action_fns(
    graphdef: nnx.GraphDef, cfg: VLAConfig, *, action_units: int, max_len: int, num_beams: int = 1
) -> tuple[Callable, Callable]:
    """Jitted `encode(params, batch) -> (enc_out [B, L, D], enc_mask [B, L] bool)` and
    `decode(params, enc_out, enc_mask) -> decoding.Generated`, greedy (`num_beams=1`) or beam
    search, every sample constrained to exactly `action_units` action units then EOS."""
    constraint = decoding.build_constraint(
        cfg.token_ids(), cfg.t5.vocab_size, cfg.t5.eos_id, num_action_units=action_units
    )

    def encode(params, batch):
        return nnx.merge(graphdef, params).encode(batch)

    def decode(params, enc_out, enc_mask):
        t5_graphdef, t5_params = nnx.split(nnx.merge(graphdef, params).t5)
        modes = jnp.full(enc_out.shape[:1], decoding.ACTIONS, jnp.int32)
        kw = dict(max_len=max_len, constraint=constraint, modes=modes)
        if num_beams == 1:
            return decoding.greedy(t5_graphdef, t5_params, enc_out, enc_mask, **kw)
        return decoding.beam_search(
            t5_graphdef, t5_params, enc_out, enc_mask, num_beams=num_beams, **kw
        )

    return jax.jit(encode), jax.jit(decode)


def infer_batch(cfg: VLAConfig, rng: jax.Array, batch: int, prompt_len: int) -> dict:
    """Scenes and prompts of `batch` samples for generation (host numpy): a fake batch of at most
    16 samples, tiled (the compute does not depend on the values)."""
    small = cfg.fake_batch(rng, min(batch, 16), prompt_len, ACTION_UNIT_TOKENS)
    fields = vla_lib.SCENE_FIELDS + vla_lib.PROMPT_FIELDS
    return {k: np.resize(small[k], (batch,) + small[k].shape[1:]) for k in fields}


def bench_infer(cfg: InferBench) -> dict[str, Any]:
    """Batch-1 latency of greedy action generation (encode + decode, and each alone) and of beam
    search, and greedy throughput at `cfg.throughput_batch`; print a table, return the results.
    Encode and decode are two jitted calls dispatched back to back, as a policy would run them."""
    cfg = cfg.resolved()
    vcfg = cfg.model_config()
    graphdef, params = nnx.split(vcfg.create(nnx.Rngs(cfg.seed)))
    params = jax.tree.map(
        lambda x: x.astype(cfg.param_dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x, params
    )
    max_len = cfg.max_len or cfg.action_units * ACTION_UNIT_TOKENS
    units = dict(action_units=cfg.action_units, max_len=max_len)
    encode, greedy = make_action_fns(graphdef, vcfg, **units)
    rng = jax.random.key(cfg.seed)
    compile_s, compiled = {}, {}

    def programs(batch_size: int, name: str):
        """Compiled (encode, greedy decode) at this batch size, inputs on the device."""
        if batch_size not in compiled:
            batch = jax.device_put(infer_batch(vcfg, rng, batch_size, cfg.prompt_len))
            enc, compile_s[f"encode_b{batch_size}"] = _compile(encode, params, batch)
            enc_out = enc(params, batch)
            dec, compile_s[f"{name}_b{batch_size}"] = _compile(greedy, params, *enc_out)
            compiled[batch_size] = batch, enc, enc_out, dec
        return compiled[batch_size]

    one, enc1, enc_out, dec1 = programs(1, "greedy")
    latency = {
        "generate": _timed(lambda: dec1(params, *enc1(params, one)), cfg.warmup, cfg.runs),
        "encode": _timed(lambda: enc1(params, one), cfg.warmup, cfg.runs),
        "decode": _timed(lambda: dec1(params, *enc_out), cfg.warmup, cfg.runs),
    }
    out = dec1(params, *enc_out)
    length = int(np.asarray(out.lengths)[0])
    if cfg.num_beams > 1:
        _, beam = make_action_fns(graphdef, vcfg, num_beams=cfg.num_beams, **units)
        beam1, compile_s[f"beam{cfg.num_beams}_b1"] = _compile(beam, params, *enc_out)
        latency["beam"] = _timed(lambda: beam1(params, *enc1(params, one)), cfg.warmup, cfg.runs)
    many, enc_n, _, dec_n = programs(cfg.throughput_batch, "greedy")
    many_s = _timed(lambda: dec_n(params, *enc_n(params, many)), cfg.warmup, cfg.runs)

    result = {
        "benchmark": "infer",
        "config": dataclasses.asdict(cfg),
        "hardware": hardware(),
        "params": t5_lib.num_params(params),
        "encoder_tokens": cfg.prompt_len + vcfg.num_encoder_tokens,
        "generated_tokens": length,
        "max_len": max_len,
        "compile_s": compile_s,
        "latency_b1": latency,
        "decode_ms_per_token": latency["decode"]["mean_s"] * 1e3 / length,
        "throughput": {
            "batch": cfg.throughput_batch,
            "call_s": many_s,
            "samples_per_s": cfg.throughput_batch / many_s["mean_s"],
        },
        "timing": "inputs resident on the device, outputs blocked on; encode and decode are two "
        f"jitted calls; params {cfg.param_dtype}, compute {cfg.dtype}",
    }
    rows = [
        (
            "model",
            f"{cfg.preset}, compute {cfg.dtype}, {result['params'] / 1e6:.2f}M params in "
            f"{cfg.param_dtype}",
        ),
        ("hardware", result["hardware"]["device"]),
        ("encoder input", f"prompt {cfg.prompt_len} + scene {vcfg.num_encoder_tokens} tokens"),
        ("answer", f"{cfg.action_units} action units = {length} tokens (max_len {max_len})"),
    ]
    names = {
        "generate": "greedy b=1 (encode+decode)",
        "encode": "  encode b=1",
        "decode": "  decode b=1",
        "beam": f"beam-{cfg.num_beams} b=1 (encode+decode)",
    }
    for key, name in names.items():
        if key in latency:
            t = latency[key]
            rows.append(
                (f"{name} ms mean / p50", f"{t['mean_s'] * 1e3:.2f} / {t['p50_s'] * 1e3:.2f}")
            )
    rows += [
        ("decode ms/token b=1", f"{result['decode_ms_per_token']:.3f}"),
        (
            f"greedy b={cfg.throughput_batch} samples/s",
            f"{cfg.throughput_batch / many_s['mean_s']:.1f}",
        ),
        ("compile s (all programs)", f"{sum(compile_s.values()):.1f}"),
    ]
    _print_table(rows)
    return result
