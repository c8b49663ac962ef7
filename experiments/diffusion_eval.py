"""Draw the goals a diffusion-stage checkpoint generates for held-out samples as a PNG grid, and
recompute its held-out table (each metric next to the copy-the-initial-state baseline).

    python -m experiments.diffusion_eval --workdir runs/diffusion_rgbd_small --out rgbd.png
    python -m experiments.diffusion_eval --workdir runs/diffusion_point_small --eval-batches 8

Grid rows, one per val sample: rgbd -- initial, true goal and generated goal image, then the same
for depth (near white, far black); point -- initial, true goal and generated goal cloud seen from
above, then from the side; vae -- goal image and its reconstruction, then depth.
"""

import dataclasses
from pathlib import Path

import jax
import tyro

from vla3d_jax import sharding
from vla3d_jax.data.pipeline import Loader
from vla3d_jax.runtime import enable_compilation_cache, write_json
from vla3d_jax.train import diffusion, diffusion_eval
from vla3d_jax.train.pretrain import load_dataset_tokenizer


@dataclasses.dataclass(frozen=True)
class DiffusionEval:
    """Goals of a diffusion-stage checkpoint on held-out samples: PNG grid and metrics."""

    workdir: str  # the run directory (train_diffusion --workdir)
    out: str = ""  # PNG path; "" = <workdir>/goals.png
    step: int | None = None  # checkpoint step; None = the latest
    data: tuple[str, ...] = ()  # datasets; () = the run's own
    samples: int = 8  # grid rows (val samples)
    eval_batches: int = 0  # > 0: recompute the held-out table over this many val batches
    steps: int = 50  # DDIM steps
    guidance: tuple[float, ...] = ()  # () the model's default; (text,) or (image, text)
    seed: int = 0  # sampling key
    json: str | None = None  # write the metrics here

    def __post_init__(self):
        if self.samples < 1 or self.steps < 1 or self.eval_batches < 0:
            raise ValueError(
                "DiffusionEval needs samples >= 1, steps >= 1 and eval_batches >= 0, got "
                f"{self.samples}, {self.steps}, {self.eval_batches}"
            )


def main(argv: list[str] | None = None) -> dict:
    args = tyro.cli(DiffusionEval, args=argv)
    enable_compilation_cache()
    model, assets = diffusion.model_from_checkpoint(args.workdir, args.step)
    run = diffusion.config_from_dict(diffusion.DiffusionConfig, assets["config"])
    run = dataclasses.replace(run, data=args.data or run.data)
    kind, tokenizer = run.kind, load_dataset_tokenizer(run.data[0])
    grid_loader = dataclasses.replace(
        run.loader, batch_size=args.samples, num_epochs=None, workers=0
    )
    batch = diffusion.trim_batch(next(Loader(run.data, "val", grid_loader, tokenizer)))
    rows = diffusion_eval.grid_rows(
        kind, model, batch, jax.random.key(args.seed), args.steps, args.guidance or None
    )
    out = Path(args.out or Path(args.workdir) / "goals.png")
    diffusion_eval.save_grid(rows, out)
    print(f"wrote {out} ({len(rows)} held-out samples, {kind})")
    metrics: dict = {}
    if args.eval_batches:
        held = diffusion.HeldOut(
            dataclasses.replace(run, eval_batches=args.eval_batches), tokenizer
        )
        mesh = sharding.make_mesh(run.mesh)
        metrics = diffusion_eval.evaluate(
            model, kind, held, mesh, steps=args.steps, guidance=args.guidance or None
        )
        print(diffusion_eval.report_table(kind, metrics, prefix=""))
    if args.json:
        write_json(args.json, {"workdir": args.workdir, "kind": kind, "metrics": metrics,
                               "grid": str(out), "steps": args.steps})  # fmt: skip
    return metrics


if __name__ == "__main__":
    main()
