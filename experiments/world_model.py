"""The world-model loop on held-out episodes: localise the object, imagine the goal (RGB-D image
and point cloud), act with and without the imagined goal -- scored against the truth.

    python -m experiments.world_model --checkpoint runs/align_small --out runs/world_model_small
    python -m experiments.world_model --debug --out runs/world_model_debug --overwrite
    python -m experiments.world_model --checkpoint DIR --out DIR --export DIR/exported

`--debug` first runs every stage on its debug config under `--debug-root` (default runs/debug):
data (`generate_debug` into `--debug-data`, default data/debug, unless a dataset is there) ->
LLM (`pretrain_debug`) -> autoencoder, RGB-D and point goal models (`diffusion_*_debug`) ->
alignment (`align_debug`), each resuming what is already there, so on a fresh clone this one
command runs the whole pipeline on CPU. Every stage trains `--debug-steps` steps (default 8, a
smoke run dominated by XLA compiles; 0: each debug config's own 20-40 steps).

On Ctrl-C (SIGINT) the batch in flight finishes, the episodes done are written as below (with
`interrupted`: done / requested in `results.json`), then the command exits.

Writes into `--out`: `results.json` (the metrics below, the generated goal spans, the protocol)
and `goals.png` (per episode: initial, imagined and true goal image; the same for depth; the
initial, imagined and true goal cloud seen from above). Metrics:

- localisation of the instruction's objects: IoU / Acc@25 / Acc@50 of the loop's boxes (and of
  the boxes the LLM wrote inside its `<image>` goal spans, where it wrote any);
- goal image PSNR / SSIM / depth RMSE (view 0) and goal cloud Chamfer-L1 (metres and the paper's
  unit sphere), each next to the copy-the-initial-state baseline (`train.diffusion_eval`);
- key-action token accuracy against the reference with the imagined goal, without a goal, and
  with the true final frame as the goal (the oracle the data trained the goal prompt with);
- with weights files supplied (`--features.inception`, `--features.clip`, `--features.pointnet`;
  nothing is downloaded): goal image FID and CLIP similarity and goal cloud P-FID over all scored
  episodes, again beside the copy baseline. Without them results.json says why each is missing.
"""

import dataclasses
import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import tyro

from vla3d_jax import geometry
from vla3d_jax import tokens as tk
from vla3d_jax.data import shards
from vla3d_jax.data.templates import goal_instruction
from vla3d_jax.eval import features
from vla3d_jax.eval.actions import action_token_counts
from vla3d_jax.eval.features.clip import CLIPConfig
from vla3d_jax.eval.features.inception import InceptionConfig
from vla3d_jax.eval.features.pointnet2 import PointNet2Config
from vla3d_jax.infer import SCENE_FIELDS, WorldModel, WorldModelConfig, split_instruction
from vla3d_jax.models.diffusion import goal_clouds
from vla3d_jax.runtime import (
    Partial,
    deferred_sigint,
    enable_compilation_cache,
    hardware,
    prepare_run_dir,
    write_json,
)
from vla3d_jax.train import diffusion_eval


@dataclasses.dataclass(frozen=True)
class FeatureWeights:
    """Weights of the feature networks, safetensors files the user supplies (nothing is
    downloaded). With a file given, its metric is computed over every scored episode, for the
    imagined goal and for the copied initial state; without one, results.json says why it is
    missing. The network configs default to the real networks."""

    inception: str = ""  # Inception-v3, pytorch-fid / torchvision names: goal image FID
    clip: str = ""  # CLIP, OpenAI or Hugging Face names: goal image CLIP similarity
    pointnet: str = ""  # PointNet++ (pointnet2_cls_ssg names): goal cloud P-FID
    inception_cfg: InceptionConfig = InceptionConfig()
    clip_cfg: CLIPConfig = CLIPConfig()
    pointnet_cfg: PointNet2Config = PointNet2Config()

    def __post_init__(self):  # checked before the loop runs, not after it
        for field in ("inception", "clip", "pointnet"):
            path = getattr(self, field)
            if path and not Path(path).is_file():
                raise ValueError(f"--features.{field}={path!r}: no such weights file")


@dataclasses.dataclass(frozen=True)
class WorldModelRun:
    """Run the world-model loop of an alignment checkpoint on held-out episodes."""

    checkpoint: str = ""  # alignment run directory ("" with --debug: the debug pipeline's)
    out: str = "runs/world_model"  # results.json and goals.png (refused when not empty)
    data: tuple[str, ...] = ()  # dataset directories; () = those the alignment run used
    split: str = "val"  # held-out split
    max_episodes: int = 16  # episodes scored (in shard order)
    batch_size: int = 4  # episodes per loop call
    seed: int = 0  # sampling seed of the diffusion models
    strip_rows: int = 8  # episodes drawn in goals.png
    loop: WorldModelConfig = WorldModelConfig()
    features: FeatureWeights = FeatureWeights()  # FID, CLIP similarity, P-FID (weights given)
    debug: bool = False  # run the debug pipeline first (see the module docstring)
    debug_root: str = "runs/debug"  # where the debug pipeline's runs live
    debug_data: str = "data/debug"  # its dataset (generated with `generate_debug` if missing)
    debug_steps: int = 8  # train steps of every debug stage (0: each config's own, 20-40)
    export: str = ""  # also export the loop's steps into this directory
    overwrite: bool = False

    def __post_init__(self):
        if not self.debug and not self.checkpoint:
            raise ValueError("--checkpoint DIR (an alignment run) is required without --debug")
        if min(self.max_episodes, self.batch_size) < 1 or self.debug_steps < 0:
            raise ValueError(f"max_episodes, batch_size must be >= 1, debug_steps >= 0: {self}")


# ------------------------------------------------------------------------ debug pipeline


def debug_pipeline(
    root: str | Path, steps: int = 0, data: str | Path = "data/debug", progress: bool = True
) -> Path:
    """Every stage on its debug config under `root` (resuming what exists) on the dataset
    `data` (generated there with `generate_debug` unless it holds one); returns the alignment
    run's directory."""
    from experiments import align, generate_data, pretrain, train_diffusion

    root = Path(root)
    if not (Path(data) / shards.INFO).exists():
        resume = ["--resume"] if Path(data).exists() else []
        generate_data.main(["--config", "generate_debug", "--out", str(data), *resume])
    data = str(data)
    extra = ([] if progress else ["--loop.no-progress"]) + (
        ["--loop.num-steps", str(steps), "--loop.eval-every", "0"] if steps else []
    )
    run = {k: str(root / k) for k in ("llm", "vae", "rgbd", "point", "align")}
    pretrain.main(["--config", "pretrain_debug", "--data", data, "--workdir", run["llm"],
                   "--resume", *extra])  # fmt: skip
    for kind in ("vae", "rgbd", "point"):
        args = ["--config", f"diffusion_{kind}_debug", "--data", data, "--workdir", run[kind]]
        if kind == "rgbd":
            args += ["--vae-workdir", run["vae"]]
        train_diffusion.main([*args, "--resume", *extra])
    align.main(["--config", "align_debug", "--data", data, "--llm-workdir", run["llm"],
                "--rgbd-workdir", run["rgbd"], "--point-workdir", run["point"],
                "--workdir", run["align"], "--resume", *extra])  # fmt: skip
    return Path(run["align"])


# ------------------------------------------------------------------------ held-out episodes


def held_out_episodes(data: tuple[str, ...], split: str, limit: int) -> list[dict[str, Any]]:
    """Up to `limit` episodes that have an `image_goal` sample and a `key_actions` sample from
    their first frame: the initial scene, the goal frame, the grounded instruction (object
    spans with their true boxes) and the reference key actions."""
    found: dict[str, dict[str, Any]] = defaultdict(dict)
    done: list[dict[str, Any]] = []
    for directory in data:
        for path in shards.shard_paths(directory, split):
            for record in shards.read_records(path):
                d = shards.decode_sample(record, str(path))
                meta = d["meta"]
                ep = found[f"{directory}:{meta['episode_id']}"]
                if meta["family"] == "image_goal":
                    ep |= {
                        "episode": meta["episode_id"],
                        "instruction": goal_instruction(meta["answer"]),
                        "scene": d["scenes"][0],
                        "goal": d["goal"]["frame"],
                    }
                elif meta["family"] == "key_actions" and meta["scene_frames"] == [0]:
                    ep["actions"] = meta["answer"]
                if {"scene", "actions"} <= set(ep) and not ep.get("taken"):
                    ep["taken"] = True
                    done.append(ep)
                    if len(done) == limit:
                        return done
    if not done:
        raise ValueError(
            f"{data}: split {split!r} has no episode with both an image_goal and a first-frame "
            "key_actions sample"
        )
    return done


def _stack(episodes: list[dict], key: str, fields=SCENE_FIELDS) -> dict[str, np.ndarray]:
    return {f: np.stack([ep[key][f] for ep in episodes]) for f in fields}


# ------------------------------------------------------------------------------ scoring


def _true_goal_cloud(wm: WorldModel, scene: dict, goal: dict, seed: int) -> dict[str, Any]:
    """The true goal cloud drawn with the pixel scores `imagine` used for its start cloud."""
    cfg = wm.model.point.cfg.clouds
    _, k_point = jax.random.split(jax.random.key(seed))
    rng_points, _ = jax.random.split(k_point)
    b = len(scene["rgb"])
    batch = {k: jnp.asarray(scene[k])[:, None] for k in SCENE_FIELDS}
    batch |= {"goal_rgb": goal["rgb"], "goal_depth": goal["depth"], "has_goal": np.ones(b, bool)}
    start = goal_clouds.start_cloud(cfg, batch, rng_points)
    g = goal_clouds.goal_cloud(cfg, batch, start)
    return {"goal_cloud": goal_clouds.to_world(cfg, g["goal"]), "goal_mask": g["goal_mask"]}


def _iou_rows(pred: list[np.ndarray], true: list[np.ndarray]) -> list[float]:
    if not pred:
        return []
    return np.asarray(geometry.box_iou(np.stack(pred), np.stack(true))).tolist()


def _iou_summary(ious: list[float]) -> dict[str, float]:
    x = np.asarray(ious, np.float64)
    if x.size == 0:
        return {"n": 0}
    return {
        "n": int(x.size),
        "IoU": 100 * float(x.mean()),
        "Acc@25": 100 * float((x >= 0.25).mean()),
        "Acc@50": 100 * float((x >= 0.5).mean()),
    }


def _fixed_points(cloud: np.ndarray, mask: np.ndarray) -> np.ndarray | None:
    """A cloud's valid xyz points, repeated in order up to its full size (the feature network
    takes clouds of one size, without a mask); None when it has no valid point."""
    idx = np.flatnonzero(mask)
    if idx.size == 0:
        return None
    return cloud[idx[np.arange(len(mask)) % idx.size], :3]


def _collect_goals(goals: dict, images: dict, clouds: dict, imagined_rgb, n: int) -> None:
    """Append the first `n` rows of a batch's goal images (in [0, 1]) and clouds."""
    goals["imagined_rgb"].append(np.asarray(imagined_rgb[:n], np.float32))
    for key in ("start_rgb", "goal_rgb"):
        goals[key].append(np.asarray(images[key][:n], np.float32) / 255.0)
    for key, cloud, mask in (("imagined_cloud", "cloud", "point_mask"),
                             ("start_cloud", "start_cloud", "point_mask"),
                             ("goal_cloud", "goal_cloud", "goal_mask")):  # fmt: skip
        pairs = zip(np.asarray(clouds[cloud][:n]), np.asarray(clouds[mask][:n]), strict=True)
        goals[key] += [r[None] for r in (_fixed_points(c, m) for c, m in pairs) if r is not None]


def _feature_metrics(w: FeatureWeights, goals: dict) -> dict[str, dict[str, Any]]:
    """FID and CLIP similarity of the imagined and of the copied initial goal image against the
    true one, and the clouds' P-FID: computed where `w` names the network's weights, else the
    reason it was not."""
    got = {k: np.concatenate(v) for k, v in goals.items() if v}
    jobs = (
        ("FID", features.fid, w.inception, w.inception_cfg, "rgb"),
        ("CLIP similarity", features.clip_similarity, w.clip, w.clip_cfg, "rgb"),
        ("P-FID", features.p_fid, w.pointnet, w.pointnet_cfg, "cloud"),
    )
    out = {}
    for name, fn, path, net, kind in jobs:
        sides = [got.get(f"{side}_{kind}") for side in ("imagined", "start", "goal")]
        if not path:
            out[name] = dataclasses.asdict(fn(sides[0], sides[2], None, net))  # says why not
        elif any(x is None for x in sides):
            missing = features.FeatureMetric(name, None, f"no scored episode has a {kind}")
            out[name] = dataclasses.asdict(missing)
        else:
            imagined, copy = (fn(x, sides[2], path, net) for x in sides[:2])
            out[name] = {"name": name, "value": imagined.value, "copy": copy.value,
                         "num_samples": list(imagined.num_samples), "weights": path}  # fmt: skip
    return out


def evaluate(
    wm: WorldModel, cfg: WorldModelRun, episodes: list[dict], stop: Callable[[], bool] | None = None
) -> dict[str, Any]:
    """Run the loop over `episodes` in batches; return metrics, texts and strip panels. With
    `stop`, asked after each batch: when it says so, the rest are left out ("episodes" counts
    those scored)."""
    vocab, pad = wm.vcfg.token_ids(), wm.tokenizer.pad_id
    action_ids = np.concatenate([vocab.aloc, vocab.arot, vocab.gripper]).astype(np.int32)
    loc_ious, span_ious = [], []
    goals: dict[str, list[np.ndarray]] = defaultdict(list)  # for the feature-network metrics
    sums: dict[str, float] = defaultdict(float)
    counts: dict[str, int] = defaultdict(int)
    texts, panels, done = [], [], 0
    for start in range(0, len(episodes), cfg.batch_size):
        chunk = episodes[start : start + cfg.batch_size]
        n = len(chunk)
        rows = chunk + [chunk[-1]] * (cfg.batch_size - n)  # pad to one batch shape
        scene, goal = _stack(rows, "scene"), _stack(rows, "goal")
        instructions = [ep["instruction"] for ep in rows]
        out = wm.run_loop(scene, instructions, seed=cfg.seed)
        oracle = wm.act(scene, instructions, goal)
        for i, ep in enumerate(chunk):
            # Boxes in the run's own workspace, as the loop's localisation step decodes them.
            truth = tk.parse_objects(ep["instruction"], wm.box_bounds).unwrap()
            keep = [k for k, o in enumerate(truth) if o.box is not None]
            loc_ious += _iou_rows([out["boxes"][i][k] for k in keep], [truth[k].box for k in keep])
            written = tk.parse_objects(out["image_text"][i], wm.box_bounds)
            if written.ok:
                spans = {o.noun: o.box for o in written.value if o.box is not None}
                for o in truth:
                    if o.box is not None and o.noun in spans:
                        span_ious += _iou_rows([spans[o.noun]], [o.box])
            texts.append({
                "episode": ep["episode"], "instruction": split_instruction(ep["instruction"])[0],
                "image_span": out["image_text"][i], "pcd_span": out["pcd_text"][i],
                "image_span_ok": bool(out["image_span_ok"][i]),
                "pcd_span_ok": bool(out["pcd_span_ok"][i]),
            })  # fmt: skip
        valid = jnp.arange(cfg.batch_size) < n
        images = {"start_rgb": scene["rgb"][:, 0], "start_depth": scene["depth"][:, 0],
                  "goal_rgb": goal["rgb"][:, 0], "goal_depth": goal["depth"][:, 0]}  # fmt: skip
        metrics = diffusion_eval.image_metrics_vs_copy(out["rgb"], out["depth"], images, valid)
        clouds = out | _true_goal_cloud(wm, scene, goal, cfg.seed)
        metrics |= diffusion_eval.point_metrics_vs_copy(clouds, valid)
        _collect_goals(goals, images, clouds, out["rgb"], n)
        for k, v in metrics.items():
            if np.isfinite(float(v)):
                sums[k] += float(v) * n
                counts[k] += n
        refs, _ = wm.tokenizer.encode_batch([ep["actions"] for ep in rows], 96)
        for name, ids in (("imagined_goal", out["ids"]), ("no_goal", out["ids_no_goal"]),
                          ("true_goal", oracle["ids"])):  # fmt: skip
            length = max(ids.shape[1], refs.shape[1])
            pred = np.pad(ids[:n], ((0, 0), (0, length - ids.shape[1])), constant_values=pad)
            ref = np.pad(refs[:n], ((0, 0), (0, length - refs.shape[1])), constant_values=pad)
            c = jax.device_get(action_token_counts(pred, ref, action_ids, vocab.act_sep, pad))
            sums[f"actions_{name}_correct"] += int(c["action_correct"])
            counts[f"actions_{name}_correct"] += int(c["action_total"])
        for i in range(n):
            if len(panels) < cfg.strip_rows:
                panels.append(_panels(wm, scene, goal, out, clouds, i))
        done += n
        if stop is not None and stop():
            break
    result = {k: sums[k] / counts[k] for k in sums if counts[k] and "actions_" not in k}
    actions = {
        name: 100.0 * sums[f"actions_{name}_correct"] / max(counts[f"actions_{name}_correct"], 1)
        for name in ("imagined_goal", "no_goal", "true_goal")
    }
    return {
        "episodes": done,
        "localization": _iou_summary(loc_ious),
        "goal_span_boxes": _iou_summary(span_ious),
        "goal_span_ok": {
            "image": float(np.mean([t["image_span_ok"] for t in texts])),
            "pcd": float(np.mean([t["pcd_span_ok"] for t in texts])),
        },
        "goal": result,
        "feature_metrics": _feature_metrics(cfg.features, goals),
        "action_token_accuracy": actions,
        "texts": texts,
        "_panels": panels,
    }


def _depth_image(depth: np.ndarray, near: float = 0.1, far: float = 3.0) -> np.ndarray:
    d = np.where(np.isfinite(depth), depth, far)
    grey = np.clip((far - d) / (far - near), 0.0, 1.0)
    return np.repeat((grey * 255).astype(np.uint8)[..., None], 3, axis=-1)


def _panels(wm: WorldModel, scene, goal, out, clouds, i: int) -> list[np.ndarray]:
    c = wm.model.point.cfg.clouds
    imagined = (np.clip(out["rgb"][i], 0, 1) * 255).round().astype(np.uint8)
    rows = [scene["rgb"][i, 0], imagined, goal["rgb"][i, 0]]
    rows += [_depth_image(d) for d in (scene["depth"][i, 0], out["depth"][i], goal["depth"][i, 0])]
    size = scene["rgb"].shape[2]
    for cloud, mask in (
        (out["start_cloud"][i], out["point_mask"][i]),
        (out["cloud"][i], out["point_mask"][i]),
        (np.asarray(clouds["goal_cloud"][i]), np.asarray(clouds["goal_mask"][i])),
    ):
        rows.append(diffusion_eval.scatter_image(np.asarray(cloud), np.asarray(mask), c.bounds_lo,
                                                 c.bounds_hi, (1, 0), size))  # fmt: skip
    return rows


def table(r: dict[str, Any]) -> str:
    g, loc, span, acts = (
        r["goal"],
        r["localization"],
        r["goal_span_boxes"],
        r["action_token_accuracy"],
    )
    fmt = lambda d, k: f"{d[k]:.2f}" if k in d else "n/a"  # noqa: E731
    lines = []
    if cut := r.get("interrupted"):
        lines += [Partial(cut["done"], cut["requested"], "episode").note(), ""]
    lines += [
        f"episodes: {r['episodes']}; goal spans well formed: image {r['goal_span_ok']['image']:.2f}"
        f", pcd {r['goal_span_ok']['pcd']:.2f}",
        "",
        "| boxes | n | IoU | Acc@25 | Acc@50 |",
        "|---|---|---|---|---|",
        f"| localisation step | {loc['n']} | {fmt(loc, 'IoU')} | {fmt(loc, 'Acc@25')} | "
        f"{fmt(loc, 'Acc@50')} |",
        f"| inside the <image> span | {span['n']} | {fmt(span, 'IoU')} | {fmt(span, 'Acc@25')} | "
        f"{fmt(span, 'Acc@50')} |",
        "",
        "| goal metric | imagined | copy initial |",
        "|---|---|---|",
    ]
    for key, label in (("psnr", "image PSNR dB"), ("ssim", "image SSIM"),
                       ("depth_rmse", "depth RMSE m"), ("chamfer_l1", "cloud Chamfer-L1 (unit)"),
                       ("chamfer_l1_m", "cloud Chamfer-L1 m")):  # fmt: skip
        lines.append(f"| {label} | {fmt(g, key)} | {fmt(g, key + '_copy')} |")
    for name, m in r.get("feature_metrics", {}).items():
        if m.get("value") is None:
            lines.append(f"| {name} | n/a: {m['reason']} | |")
        else:
            lines.append(f"| {name} | {m['value']:.4g} | {m['copy']:.4g} |")
    lines += [
        "",
        "| key actions | token accuracy % |",
        "|---|---|",
        *(f"| {k.replace('_', ' ')} | {v:.1f} |" for k, v in acts.items()),
    ]
    return "\n".join(lines)


def run(cfg: WorldModelRun, world: WorldModel | None = None) -> dict[str, Any]:
    """Run `cfg` (with an already loaded `world` model, if given); return the results."""
    out = prepare_run_dir(cfg.out, overwrite=cfg.overwrite)
    t0 = time.time()
    checkpoint = cfg.checkpoint
    if cfg.debug:
        aligned = debug_pipeline(cfg.debug_root, cfg.debug_steps, cfg.debug_data)
        checkpoint = checkpoint or str(aligned)
    wm = world or WorldModel.from_checkpoint(checkpoint, cfg.loop)
    data = cfg.data or tuple(wm.assets["data"])
    episodes = held_out_episodes(data, cfg.split, cfg.max_episodes)
    t1 = time.time()
    with deferred_sigint() as sigint:  # Ctrl-C: stop after the batch, write what is done
        result = evaluate(wm, cfg, episodes, stop=lambda: sigint.requested)
    done = result["episodes"]
    cut = Partial(done, len(episodes), "episode") if done < len(episodes) else None
    if cut:
        result["interrupted"] = cut.record()
    panels = result.pop("_panels")
    if panels:
        diffusion_eval.save_grid(panels, out / "goals.png")
    result["protocol"] = {
        "checkpoint": checkpoint, "data": list(data), "split": cfg.split, "seed": cfg.seed,
        "condition": wm.condition, "goal_boxes": wm.goal_boxes,
        "loop": dataclasses.asdict(wm.cfg), "hardware": hardware(),
        "wall_s": {"setup": round(t1 - t0, 1), "loop": round(time.time() - t1, 1)},
    }  # fmt: skip
    if cfg.export:
        from vla3d_jax.export.world_model import export_world_model

        result["export"] = export_world_model(wm, cfg.export)["files"]
    write_json(out / "results.json", result)
    print(table(result))
    print(f"wrote {out / 'results.json'} and {out / 'goals.png'}")
    if cut:
        raise cut.error(out)
    return result


def main(argv: list[str] | None = None) -> dict[str, Any]:
    cfg = tyro.cli(WorldModelRun, args=argv)
    enable_compilation_cache()
    return run(cfg)


if __name__ == "__main__":
    main()
