"""PyTorch side-by-side of the T5 training step: Hugging Face `T5ForConditionalGeneration` (T5
v1.1 gated-GELU, untied head) built with our preset's T5 sizes, trained with AdamW (bf16 autocast
on CUDA) on random encoder embeddings of the length our model's encoder sees (prompt + S*Q scene
tokens) and random answer ids. Prints a table and writes JSON.

    python -m experiments.torch_t5_bench --preset small --json runs/bench/torch_t5.json
    python -m experiments.bench train --part t5 --json runs/bench/train_t5.json
    python -m experiments.torch_t5_bench --preset small --jax-json runs/bench/train_t5.json

It covers the T5 part only (no 3D encoder, no Q-Former): compare it with `bench train --part t5`
(same sizes, same task), which `--jax-json` turns into a step-time ratio. Needs `torch` and
`transformers`, which are not dependencies of this project: install them beside it to run this.
"""

import dataclasses
import os
import time
from typing import Any

import tyro

from vla3d_jax import bench_model
from vla3d_jax.runtime import write_json
from vla3d_jax.train.pretrain import PretrainConfig

NOTE = "T5 part only: no 3D scene encoder or Q-Former; random inputs_embeds stand in for them"


@dataclasses.dataclass(frozen=True)
class TorchT5Bench:
    """The T5 training step in PyTorch with the sizes of `bench train --part t5`."""

    preset: str = "small"  # VLAConfig preset whose T5 is built: "debug" or "small"
    vocab_size: int | None = None  # None: the preset's vocabulary
    batch_size: int | None = None  # None: the preset's (bench_model.SIZES)
    prompt_len: int | None = None  # prompt tokens; the encoder sees these + S*Q scene tokens
    answer_len: int | None = None  # answer (label) tokens
    steps: int = 20  # timed train steps
    warmup: int = 3  # untimed steps first
    device: str = "auto"  # "cuda", "cpu", or "auto" (cuda when available)
    bf16: bool = True  # bf16 autocast on CUDA (params and optimiser stay float32)
    compile: bool = False  # wrap the model in torch.compile (HF eager otherwise)
    jax_json: str | None = None  # a `bench train` result to compare with (step-time ratio)
    seed: int = 0
    json: str | None = None  # write the results here

    def __post_init__(self):
        if self.preset not in ("debug", "small"):
            raise ValueError(f"--preset must be 'debug' or 'small', got {self.preset!r}")
        if self.device not in ("auto", "cuda", "cpu"):
            raise ValueError(f"--device must be 'auto', 'cuda' or 'cpu', got {self.device!r}")

    def train_bench(self) -> bench_model.TrainBench:
        """Our benchmark's config of the same sizes (it validates them and fills the preset's)."""
        return bench_model.TrainBench(
            preset=self.preset, part="t5", dtype="float32", vocab_size=self.vocab_size,
            batch_size=self.batch_size, prompt_len=self.prompt_len, answer_len=self.answer_len,
            steps=self.steps, warmup=self.warmup, seed=self.seed,
        ).resolved()  # fmt: skip


def _import_torch() -> tuple[Any, Any]:
    try:
        import torch
        import transformers
    except ImportError as err:
        raise SystemExit(
            f"torch_t5_bench: PyTorch and Hugging Face transformers are not installed ({err}). "
            "They are not dependencies of vla3d-jax; install both (pip install torch "
            "transformers) to run the side-by-side."
        ) from None
    return torch, transformers


def hf_config(transformers: Any, t5: Any) -> Any:
    """A `transformers.T5Config` with the sizes and ids of our `T5Config` `t5`."""
    return transformers.T5Config(
        vocab_size=t5.vocab_size, d_model=t5.d_model, d_kv=t5.d_kv, d_ff=t5.d_ff,
        num_layers=t5.num_encoder_layers, num_decoder_layers=t5.num_decoder_layers,
        num_heads=t5.num_heads, relative_attention_num_buckets=t5.relative_attention_num_buckets,
        relative_attention_max_distance=t5.relative_attention_max_distance,
        dropout_rate=t5.dropout_rate, feed_forward_proj="gated-gelu", tie_word_embeddings=False,
        pad_token_id=t5.pad_id, eos_token_id=t5.eos_id, decoder_start_token_id=t5.decoder_start_id,
    )  # fmt: skip


def run(cfg: TorchT5Bench) -> dict[str, Any]:
    sizes = cfg.train_bench()
    ours = _jax_result(cfg.jax_json, sizes) if cfg.jax_json else None  # checked before timing
    torch, transformers = _import_torch()
    vcfg = sizes.model_config()
    t5 = vcfg.t5
    device = cfg.device
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    if device == "cuda" and not torch.cuda.is_available():
        raise SystemExit("torch_t5_bench: --device cuda, but torch sees no CUDA device")
    torch.manual_seed(cfg.seed)
    b, dec_len = sizes.batch_size, sizes.answer_len
    enc_len = sizes.prompt_len + vcfg.num_encoder_tokens
    model = transformers.T5ForConditionalGeneration(hf_config(transformers, t5)).to(device)
    model.train()
    params = sum(p.numel() for p in model.parameters())
    # Our pretraining optimiser: AdamW, weight decay 0.05, global-norm clipping at 1.
    opt_cfg = PretrainConfig().optimizer
    optimizer = torch.optim.AdamW(
        model.parameters(), lr=opt_cfg.peak_lr, betas=(opt_cfg.b1, opt_cfg.b2), eps=opt_cfg.eps,
        weight_decay=opt_cfg.weight_decay, fused=device == "cuda",
    )  # fmt: skip
    forward = torch.compile(model) if cfg.compile else model
    embeds = torch.randn(b, enc_len, t5.d_model, device=device)
    mask = torch.ones(b, enc_len, dtype=torch.long, device=device)
    first = max(t5.pad_id, t5.eos_id) + 1
    labels = torch.randint(first, t5.vocab_size, (b, dec_len), device=device)
    amp = cfg.bf16 and device == "cuda"

    def step():
        with torch.autocast(device_type=device, dtype=torch.bfloat16, enabled=amp):
            loss = forward(inputs_embeds=embeds, attention_mask=mask, labels=labels).loss
        loss.backward()
        if opt_cfg.grad_clip_norm is not None:
            torch.nn.utils.clip_grad_norm_(model.parameters(), opt_cfg.grad_clip_norm)
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        return loss.detach()

    def sync():
        if device == "cuda":
            torch.cuda.synchronize()

    t0 = time.perf_counter()
    step()
    sync()
    first_step_s = time.perf_counter() - t0
    for _ in range(cfg.warmup):
        step()
    sync()
    if device == "cuda":
        torch.cuda.reset_peak_memory_stats()
    times = []
    for _ in range(cfg.steps):
        t0 = time.perf_counter()
        loss = step()
        sync()
        times.append(time.perf_counter() - t0)
    loss = float(loss)
    times.sort()
    mean = sum(times) / len(times)
    tokens = b * (enc_len + dec_len)
    kind = torch.cuda.get_device_name() if device == "cuda" else "cpu"
    peak = bench_model.peak_flops(kind) if device == "cuda" else None
    flops = bench_model.t5_train_flops(t5, b, enc_len, dec_len)["total"]
    result = {
        "benchmark": "torch_t5_train",
        "note": NOTE,
        "config": dataclasses.asdict(cfg),
        "sizes": {
            "batch": b,
            "encoder_len": enc_len,
            "decoder_len": dec_len,
            "prompt_len": sizes.prompt_len,
            "scene_tokens": vcfg.num_encoder_tokens,
        },  # fmt: skip
        "hardware": {
            "device": kind,
            "torch": torch.__version__,
            "transformers": transformers.__version__,
            "cpu_count": os.cpu_count(),
        },
        "params": params,
        "autocast_bf16": amp,
        "first_step_s": first_step_s,
        "step_s": {"mean_s": mean, "p50_s": times[len(times) // 2]},
        "samples_per_s": b / mean,
        "tokens_per_s": tokens / mean,
        "t5_analytic_flops_per_step": flops,
        "mfu_analytic": None if peak is None else flops / mean / peak,
        "peak_memory_bytes": torch.cuda.max_memory_allocated() if device == "cuda" else None,
        "final_loss": loss,
    }
    if ours is not None:
        result["vs_jax"] = _compare(cfg.jax_json, ours, result)
    _print(result)
    return result


def _jax_result(path: str, sizes: bench_model.TrainBench) -> dict[str, Any]:
    """Our `bench train` JSON at `path`; refuses results of other sizes."""
    ours = bench_model.load_result(path, "train")
    theirs = ours["config"]
    for name in ("preset", "batch_size", "prompt_len", "answer_len"):
        if theirs.get(name) != getattr(sizes, name):
            raise SystemExit(
                f"--jax-json {path}: {name}={theirs.get(name)!r} there, {getattr(sizes, name)!r} "
                "here; run both with the same sizes"
            )
    return ours


def _compare(path: str, ours: dict, result: dict) -> dict[str, Any]:
    """Step-time ratio against our `bench train` result `ours` (read from `path`)."""
    theirs = ours["config"]
    jax_s = ours["step_s"]["mean_s"]
    return {
        "jax_json": path,
        "jax_part": theirs.get("part", "vla"),
        "jax_device": ours["hardware"]["device"],
        "jax_dtype": theirs.get("dtype"),
        "jax_step_s": jax_s,
        "torch_over_jax_step_time": result["step_s"]["mean_s"] / jax_s,
    }


def _print(r: dict[str, Any]) -> None:
    s = r["sizes"]
    rows = [
        ("note", r["note"]),
        ("device", f"{r['hardware']['device']} (torch {r['hardware']['torch']}, "
                   f"transformers {r['hardware']['transformers']})"),
        ("model", f"HF T5ForConditionalGeneration, {r['params'] / 1e6:.2f}M params, "
                  f"bf16 autocast {'on' if r['autocast_bf16'] else 'off'}"),
        ("batch", f"{s['batch']} x (encoder {s['encoder_len']} = prompt {s['prompt_len']} + "
                  f"scene {s['scene_tokens']}, decoder {s['decoder_len']})"),
        ("first step s", f"{r['first_step_s']:.2f}"),
        ("step ms (mean / p50)", f"{r['step_s']['mean_s'] * 1e3:.2f} / "
                                 f"{r['step_s']['p50_s'] * 1e3:.2f}"),
        ("samples/s", f"{r['samples_per_s']:.1f}"),
        ("tokens/s (encoder+decoder)", f"{r['tokens_per_s']:.0f}"),
        ("GFLOP/step analytic 6ND+attn", f"{r['t5_analytic_flops_per_step'] / 1e9:.2f}"),
        ("MFU % analytic (bf16 peak)", "n/a" if r["mfu_analytic"] is None
                                       else f"{100 * r['mfu_analytic']:.1f}"),
        ("peak memory GiB", "n/a" if r["peak_memory_bytes"] is None
                            else f"{r['peak_memory_bytes'] / 2**30:.2f}"),
    ]  # fmt: skip
    if "vs_jax" in r:
        v = r["vs_jax"]
        rows.append((f"torch / jax step time (jax {v['jax_part']})",
                     f"{v['torch_over_jax_step_time']:.2f} (jax {v['jax_step_s'] * 1e3:.2f} ms "
                     f"{v['jax_dtype']} on {v['jax_device']})"))  # fmt: skip
    width = max(len(name) for name, _ in rows)
    for name, value in rows:
        print(f"{name:<{width}}  {value}")


def main(argv: list[str] | None = None) -> dict[str, Any]:
    cfg = tyro.cli(TorchT5Bench, args=argv)
    result = run(cfg)
    if cfg.json:
        os.makedirs(os.path.dirname(os.path.abspath(cfg.json)), exist_ok=True)
        write_json(cfg.json, result)
        print(f"wrote {cfg.json}")
    return result


if __name__ == "__main__":
    main()
