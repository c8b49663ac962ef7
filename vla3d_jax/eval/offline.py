"""Offline evaluation of a pretrained 3D-VLA checkpoint on held-out samples: answers are
generated (constrained where the family asks for a box or actions) and scored per task family.

    report = evaluate_offline("runs/pretrain_small", max_samples=512)
    print(report["table"])

Families and their metrics (the paper's tables): task caption, dense caption, embodied and
what-if QA, verification -> BLEU-1..4 / METEOR / ROUGE-L / EM@1; localization -> IoU, Acc@25,
Acc@50 against the true box; key / dense actions -> token accuracy and mean absolute error of
the decoded 7-DoF actions against the reference tokens (so the reference carries the bins'
quantisation); image / point-cloud goal answers -> the same text metrics on the span.
"""

import dataclasses
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np
from flax import nnx

from vla3d_jax import tokens as tk
from vla3d_jax.data.pipeline import Loader, LoaderConfig
from vla3d_jax.data.templates import FAMILIES
from vla3d_jax.eval.actions import action_errors, action_token_accuracy
from vla3d_jax.eval.localization import localization_scores
from vla3d_jax.eval.text import caption_metrics
from vla3d_jax.models import vla as vla_lib
from vla3d_jax.train import checkpoint as ckpt_lib
from vla3d_jax.train.loop import CHECKPOINT_DIR
from vla3d_jax.train.pretrain import model_from_checkpoint

TEXT_FAMILIES = (
    "task_caption", "dense_caption", "embodied_qa", "what_if_qa", "verification",
    "image_goal", "pcd_goal",
)  # fmt: skip
ACTION_FAMILIES = ("key_actions", "dense_actions", "goal_key_actions")
_TEXT_METRICS = ("BLEU-1", "BLEU-2", "BLEU-3", "BLEU-4", "METEOR", "ROUGE-L", "EM@1")


@dataclasses.dataclass(frozen=True)
class OfflineConfig:
    """Offline evaluation of a pretraining checkpoint."""

    checkpoint: str  # the pretraining workdir
    step: int | None = None  # the checkpoint's step; None = the latest saved
    data: tuple[str, ...] = ()  # dataset directories; () = those the run trained on
    split: str = "val"  # held-out split
    max_samples: int = 512  # samples scored (in loader order, one pass at most)
    batch_size: int = 16
    num_beams: int = 1  # 1 = greedy; the paper decodes with 3 beams
    max_len: int = 96  # generated tokens per answer
    text_backend: str = "auto"  # "auto" / "coco" / "python" (see eval/text.py)


def load_for_inference(workdir: str | Path, step: int | None = None):
    """(VLAConfig, tokenizer, graphdef, params, assets) of a checkpoint, params on device."""
    vcfg, tokenizer, pure, assets = model_from_checkpoint(workdir, step)
    abstract = nnx.eval_shape(lambda: vcfg.create(nnx.Rngs(0)))
    graphdef, state = nnx.split(abstract)
    nnx.replace_by_pure_dict(state, pure)
    return vcfg, tokenizer, graphdef, jax.device_put(state), assets


def _bounds(assets: dict[str, Any]) -> tuple[tk.BoxBounds, tk.ActionBounds]:
    return tk.BoxBounds(**assets["box_bounds"]), tk.ActionBounds(**assets["action_bounds"])


def collect(cfg: OfflineConfig):
    """Generate answers for up to `max_samples` held-out samples; per family lists of
    predictions, references, ids and targets."""
    vcfg, tokenizer, graphdef, params, assets = load_for_inference(cfg.checkpoint, cfg.step)
    run = assets["config"]
    data = cfg.data or tuple(run["data"])
    loader_cfg = LoaderConfig(
        batch_size=cfg.batch_size,
        max_prompt_tokens=run["loader"]["max_prompt_tokens"],
        max_answer_tokens=run["loader"]["max_answer_tokens"],
        max_scenes=run["loader"]["max_scenes"],
        num_epochs=1,
        goal_fields=False,
        read_threads=1,
    )
    generate = vla_lib.make_generate(graphdef, max_len=cfg.max_len, num_beams=cfg.num_beams)
    out: dict[str, dict[str, list]] = {}
    seen = 0
    for batch in Loader(data, cfg.split, loader_cfg, tokenizer):
        if seen >= cfg.max_samples:
            break
        ids = np.asarray(generate(params, batch).ids)
        preds = vla_lib.decode_answers(ids, tokenizer)
        refs = tokenizer.decode_batch(batch["answer_ids"])
        for i in range(min(len(preds), cfg.max_samples - seen)):
            fam = FAMILIES[int(batch["family"][i])]
            d = out.setdefault(fam, {k: [] for k in ("pred", "ref", "pred_ids", "ref_ids", "box")})
            d["pred"].append(preds[i])
            d["ref"].append(refs[i])
            d["pred_ids"].append(ids[i])
            d["ref_ids"].append(np.asarray(batch["answer_ids"][i]))
            d["box"].append(np.asarray(batch["target_box"][i]) if batch["has_box"][i] else None)
        seen += len(preds)
    if not out:
        raise ValueError(f"{data}: split {cfg.split!r} gave no full batch of {cfg.batch_size}")
    return vcfg, tokenizer, assets, out


def _same_length(a: np.ndarray, b: np.ndarray, pad: int) -> tuple[np.ndarray, np.ndarray]:
    n = max(a.shape[1], b.shape[1])
    grow = lambda x: np.pad(x, ((0, 0), (0, n - x.shape[1])), constant_values=pad)  # noqa: E731
    return grow(a), grow(b)


def score(vcfg, assets, out: dict[str, dict[str, list]], backend: str = "auto") -> dict:
    box_bounds, action_bounds = _bounds(assets)
    results: dict[str, Any] = {}
    for fam, d in sorted(out.items()):
        n = len(d["pred"])
        if fam in TEXT_FAMILIES:
            s = caption_metrics(d["pred"], d["ref"], backend=backend)
            results[fam] = {"n": n, **s.scores, "unavailable": dict(s.unavailable)}
        elif fam == "localization":
            keep = [i for i, b in enumerate(d["box"]) if b is not None]
            boxes = np.stack([d["box"][i] for i in keep])
            loc = localization_scores([d["pred"][i] for i in keep], boxes, box_bounds)
            results[fam] = {
                "n": loc.num_samples,
                "IoU": loc.iou,
                "Acc@25": loc.acc_25,
                "Acc@50": loc.acc_50,
                "parse_failures": loc.num_parse_failures,
            }
        elif fam in ACTION_FAMILIES:
            refs = [tk.parse_actions(r, action_bounds) for r in d["ref"]]
            ok = [i for i, r in enumerate(refs) if r.ok]
            err = action_errors(
                [d["pred"][i] for i in ok], [refs[i].value for i in ok], bounds=action_bounds
            )
            pred, ref = _same_length(
                np.stack(d["pred_ids"]), np.stack(d["ref_ids"]), vcfg.t5.pad_id
            )
            acc = action_token_accuracy(pred, ref, vcfg.token_ids(), pad_id=vcfg.t5.pad_id)
            results[fam] = {
                "n": n,
                "token_accuracy": acc["action"],
                "position_mae_m": err.position_mae,
                "rotation_mae_rad": err.rotation_mae,
                "gripper_mae": err.gripper_mae,
                "parse_failures": err.num_parse_failures,
            }
    return results


def table(results: dict[str, Any]) -> str:
    """The paper-style markdown tables (reasoning, localization, actions)."""
    lines = [
        "| family | n | " + " | ".join(_TEXT_METRICS) + " |",
        "|---|---|" + "---|" * len(_TEXT_METRICS),
    ]
    fmt = lambda r, k: f"{r[k]:.2f}" if k in r else "n/a"  # noqa: E731
    for fam in TEXT_FAMILIES:
        if fam in results:
            r = results[fam]
            cells = [fmt(r, k) for k in _TEXT_METRICS]
            lines.append(f"| {fam} | {r['n']} | " + " | ".join(cells) + " |")
    if "localization" in results:
        r = results["localization"]
        lines += [
            "",
            "| localization | n | IoU | Acc@25 | Acc@50 | parse failures |",
            "|---|---|---|---|---|---|",
            f"| 3D boxes | {r['n']} | {r['IoU']:.2f} | {r['Acc@25']:.2f} | {r['Acc@50']:.2f} "
            f"| {r['parse_failures']} |",
        ]
    acts = [f for f in ACTION_FAMILIES if f in results]
    if acts:
        lines += [
            "",
            "| actions | n | token acc % | position MAE (m) | rotation MAE (rad) | gripper MAE "
            "| parse failures |",
            "|---|---|---|---|---|---|---|",
        ]
        for fam in acts:
            r = results[fam]
            lines.append(
                f"| {fam} | {r['n']} | {r['token_accuracy']:.1f} | {r['position_mae_m']:.4f} | "
                f"{r['rotation_mae_rad']:.4f} | {r['gripper_mae']:.3f} | {r['parse_failures']} |"
            )
    return "\n".join(lines)


def evaluate_offline(cfg: OfflineConfig) -> dict[str, Any]:
    """-> {"config", "results" (per family), "table" (markdown), "samples" (per family, each
    scored answer as {"prediction", "reference"}, in loader order)}. The config names the
    step evaluated (the latest saved one when `cfg.step` is None)."""
    step = ckpt_lib.resolve_step(Path(cfg.checkpoint) / CHECKPOINT_DIR, cfg.step)
    cfg = dataclasses.replace(cfg, step=step)
    vcfg, _, assets, out = collect(cfg)
    results = score(vcfg, assets, out, cfg.text_backend)
    samples = {
        fam: [{"prediction": p, "reference": r} for p, r in zip(d["pred"], d["ref"], strict=True)]
        for fam, d in sorted(out.items())
    }
    return {
        "config": dataclasses.asdict(cfg),
        "results": results,
        "table": table(results),
        "samples": samples,
    }


__all__: Sequence[str] = ("OfflineConfig", "evaluate_offline", "load_for_inference")
