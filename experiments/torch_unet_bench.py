"""PyTorch side-by-side of the RGB-D goal model's UNet training step: diffusers
`UNet2DConditionModel` built with our preset's UNet configuration (widths, layers per block,
which blocks cross-attend, heads, conditioning width, 16 -> 8 channels, latent resolution),
trained with AdamW (bf16 autocast on CUDA) on random noisy latents, timesteps and conditioning
against a random target -- what `bench diffusion --parts unet` times for our JAX UNet. Prints a
table and writes JSON.

    python -m experiments.bench diffusion --parts unet --json runs/bench/jax_unet.json
    python -m experiments.torch_unet_bench --preset small --jax-json runs/bench/jax_unet.json \\
        --json runs/bench/torch_unet.json

`--jax-json` (a `bench diffusion` result) adds the samples/s ratio JAX / PyTorch. Needs `torch`
and `diffusers`, which are not dependencies of this project: install them beside it to run this.
"""

import dataclasses
import time
from typing import Any

import tyro

from vla3d_jax import bench_diffusion, bench_model
from vla3d_jax.runtime import write_json


@dataclasses.dataclass(frozen=True)
class TorchUNetBench:
    """The UNet training step in PyTorch / diffusers at the sizes of `bench diffusion`."""

    preset: str = "small"  # diffusion preset whose UNet is built: "debug" or "small"
    batch_size: int | None = None  # None: the preset's (bench_diffusion.SIZES)
    image_size: int | None = None  # image side; the latents are this / the autoencoder's factor
    prompt_len: int = 64  # conditioning tokens (our loader's prompt length)
    steps: int = 20  # timed train steps
    warmup: int = 3  # untimed steps first
    device: str = "auto"  # "cuda", "cpu", or "auto" (cuda when available)
    bf16: bool = True  # bf16 autocast on CUDA (params and optimiser stay float32)
    compile: bool = False  # wrap the model in torch.compile
    jax_json: str | None = None  # a `bench diffusion` result to compare with (samples/s ratio)
    seed: int = 0
    json: str | None = None  # write the results here

    def __post_init__(self):
        if self.preset not in ("debug", "small"):
            raise ValueError(f"--preset must be 'debug' or 'small', got {self.preset!r}")
        if self.device not in ("auto", "cuda", "cpu"):
            raise ValueError(f"--device must be 'auto', 'cuda' or 'cpu', got {self.device!r}")

    def jax_bench(self) -> bench_diffusion.DiffusionBench:
        """Our benchmark's config of the same sizes (it validates them and fills the preset's)."""
        return bench_diffusion.DiffusionBench(
            preset=self.preset, dtype="float32", parts=("unet",), batch_size=self.batch_size,
            image_size=self.image_size, prompt_len=self.prompt_len, seed=self.seed,
        ).resolved()  # fmt: skip


def _import_torch() -> tuple[Any, Any]:
    try:
        import diffusers
        import torch
    except ImportError as err:
        raise SystemExit(
            f"torch_unet_bench: PyTorch and diffusers are not installed ({err}). They are not "
            "dependencies of vla3d-jax; install both (pip install torch diffusers) to run the "
            "side-by-side."
        ) from None
    return torch, diffusers


def diffusers_kwargs(unet: Any, sample_size: int) -> dict[str, Any]:
    """`UNet2DConditionModel` arguments for our `UNetConfig` (diffusers calls the number of heads
    `attention_head_dim` in this model, a historical misnomer it keeps for SD checkpoints)."""
    n = len(unet.block_out_channels)
    down = ["CrossAttnDownBlock2D" if a else "DownBlock2D" for a in unet.cross_attention]
    up = ["CrossAttnUpBlock2D" if unet.cross_attention[n - 1 - i] else "UpBlock2D"
          for i in range(n)]  # fmt: skip
    return dict(
        sample_size=sample_size, in_channels=unet.in_channels, out_channels=unet.out_channels,
        down_block_types=tuple(down), up_block_types=tuple(up),
        mid_block_type="UNetMidBlock2DCrossAttn", block_out_channels=unet.block_out_channels,
        layers_per_block=unet.layers_per_block, attention_head_dim=unet.attention_heads,
        cross_attention_dim=unet.cross_attention_dim, norm_num_groups=unet.norm_groups,
        transformer_layers_per_block=unet.transformer_depth, flip_sin_to_cos=True, freq_shift=0,
        use_linear_projection=True,  # our Transformer2D's proj_in / proj_out are linears
    )  # fmt: skip


def jax_unet_result(path: str, batch: int) -> dict[str, Any]:
    """The UNet training part of a `bench diffusion` JSON, checked before any work is done."""
    unet = bench_model.load_result(path, "diffusion").get("train", {}).get("unet")
    if unet is None:
        raise SystemExit(f"--jax-json {path}: has no train.unet result (run it with --parts unet)")
    if unet["batch"] != batch:
        raise SystemExit(
            f"--jax-json {path}: batch {unet['batch']} there, {batch} here; use the same sizes"
        )
    return unet


def run(cfg: TorchUNetBench) -> dict[str, Any]:
    torch, diffusers = _import_torch()
    jcfg = cfg.jax_bench()
    ours = jax_unet_result(cfg.jax_json, jcfg.batch_size) if cfg.jax_json else None
    mcfgs = bench_diffusion.model_configs(jcfg)
    unet = mcfgs["rgbd"].unet
    side = jcfg.image_size // mcfgs["vae"].downsample_factor
    device = (
        cfg.device if cfg.device != "auto" else ("cuda" if torch.cuda.is_available() else "cpu")
    )
    torch.manual_seed(cfg.seed)
    model = diffusers.UNet2DConditionModel(**diffusers_kwargs(unet, side)).to(device)
    params = sum(p.numel() for p in model.parameters())
    step_model = torch.compile(model) if cfg.compile else model
    opt = torch.optim.AdamW(model.parameters(), lr=2e-4, weight_decay=0.01)
    b = jcfg.batch_size
    x = torch.randn(b, unet.in_channels, side, side, device=device)
    target = torch.randn(b, unet.out_channels, side, side, device=device)
    t = torch.randint(0, 1000, (b,), device=device)
    cond = torch.randn(b, cfg.prompt_len, unet.cross_attention_dim, device=device)
    mask = torch.ones(b, cfg.prompt_len, dtype=torch.bool, device=device)
    autocast = torch.autocast("cuda", dtype=torch.bfloat16, enabled=cfg.bf16 and device == "cuda")

    def step() -> float:
        with autocast:
            out = step_model(x, t, encoder_hidden_states=cond, encoder_attention_mask=mask).sample
            loss = torch.nn.functional.mse_loss(out.float(), target)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        return loss

    sync = torch.cuda.synchronize if device == "cuda" else (lambda: None)
    for _ in range(cfg.warmup):
        step()
    sync()
    times = []
    for _ in range(cfg.steps):
        t0 = time.perf_counter()
        loss = step()
        sync()
        times.append(time.perf_counter() - t0)
    mean = sum(times) / len(times)
    result = {
        "benchmark": "torch_unet",
        "config": dataclasses.asdict(cfg),
        "device": torch.cuda.get_device_name() if device == "cuda" else "cpu",
        "torch": torch.__version__,
        "diffusers": diffusers.__version__,
        "unet": diffusers_kwargs(unet, side),
        "params": params,
        "batch": b,
        "step_s": {"mean_s": mean, "p50_s": sorted(times)[len(times) // 2]},
        "samples_per_s": b / mean,
        "final_loss": float(loss.detach()),
    }
    rows = [("model", f"diffusers UNet2DConditionModel, {params / 1e6:.2f}M params"),
            ("device", result["device"]), ("batch x latents", f"{b} x {side}x{side}x16"),
            ("step ms (mean)", f"{mean * 1e3:.2f}"), ("samples/s", f"{b / mean:.1f}")]  # fmt: skip
    if ours is not None:
        result["jax_samples_per_s"] = ours["images_per_s"]
        result["ratio_jax_over_torch"] = ours["images_per_s"] / (b / mean)
        rows.append(("JAX / PyTorch samples/s", f"{result['ratio_jax_over_torch']:.2f}"))
    width = max(len(r[0]) for r in rows)
    for name, value in rows:
        print(f"{name:<{width}}  {value}")
    if cfg.json:
        write_json(cfg.json, result)
    return result


if __name__ == "__main__":
    run(tyro.cli(TorchUNetBench))
