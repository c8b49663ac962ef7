"""The end-to-end path that exists today, from pixels to interaction tokens and back.

Synthetic two-view RGB-D tabletop scenes are lifted and fused into point clouds on a device
mesh, each object's 3D box is recovered from segmentation, written as a grounding answer with
`<obj>` and `<loc>` tokens, tokenised with a SentencePiece model trained on the answers, decoded,
parsed back, and scored by 3D IoU against the true boxes.

    python -m experiments.demo                        # default config `demo`, about a minute on CPU
    python -m experiments.demo --config demo_debug    # seconds
    python -m experiments.demo --help                 # every field
"""

import functools
import time

import jax
import jax.numpy as jnp
import numpy as np

from vla3d_jax import geometry, sharding, synthetic, tokens
from vla3d_jax.configs import DemoConfig, cli
from vla3d_jax.point_sampling import farthest_point_sampling
from vla3d_jax.runtime import enable_compilation_cache, prepare_run_dir, write_json

# Two fixed views of the table: front and left, both looking at its centre from 0.8 m away.
_EYES = ((0.8, 0.0, 0.6), (0.0, 0.8, 0.6))
_TARGET = (0.0, 0.0, 0.05)
_FOVY = 55.0
_MAX_DEPTH = 5.0  # metres; the ground plane beyond it is dropped
_TEMPLATES = (
    "<scene></scene> Locate {obj} in the scene.",
    "<scene></scene> Where is {obj}?",
    "<scene></scene> Find the 3D box of {obj}.",
)


def perceive(scene: synthetic.BoxScene, K, cam2world, cfg: DemoConfig):
    """One scene -> (boxes [K, 6], present [K], sampled points [P, 3], real point count)."""
    rgb, depth, seg = synthetic.render_boxes(scene, K, cam2world, cfg.height, cfg.width)
    cloud = geometry.fuse_views(depth, K, cam2world, rgb=rgb, seg=seg, max_depth=_MAX_DEPTH)
    boxes, present = geometry.boxes_from_segmentation(
        cloud.points, cloud.valid, cloud.seg, scene.box_ids
    )
    sample = farthest_point_sampling(cloud.points, cloud.valid, cfg.num_points)
    return boxes, present, cloud.points[sample.indices], sample.count


def _iou_stats(pred: np.ndarray, true: np.ndarray) -> dict[str, float]:
    iou = np.asarray(geometry.box_iou(pred, true))
    return {
        "iou": float(iou.mean()),
        "acc25": float((iou > 0.25).mean()),
        "acc50": float((iou > 0.5).mean()),
    }


def run(cfg: DemoConfig) -> dict:
    """Run the demo and return its results (also written to `cfg.out_dir/results.json`)."""
    out = prepare_run_dir(cfg.out_dir, overwrite=cfg.overwrite)
    mesh = sharding.make_mesh(cfg.mesh)
    scenes, colour_names = synthetic.random_scenes(
        np.random.default_rng(cfg.seed), cfg.num_scenes, cfg.objects_per_scene
    )
    eyes, target = jnp.asarray(_EYES), jnp.asarray(_TARGET)
    cam2world = geometry.look_at(eyes, jnp.broadcast_to(target, eyes.shape))  # [V, 4, 4]
    K = jnp.broadcast_to(geometry.intrinsics_from_fovy(_FOVY, cfg.height, cfg.width), (2, 3, 3))

    # Scenes are the batch: shard them over every device of the mesh.
    scenes = sharding.shard_batch(jax.tree.map(np.asarray, scenes), mesh)
    step = jax.jit(jax.vmap(functools.partial(perceive, cfg=cfg), in_axes=(0, None, None)))
    t0 = time.perf_counter()
    compiled = step.lower(scenes, K, cam2world).compile()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    boxes, present, points, counts = jax.block_until_ready(compiled(scenes, K, cam2world))
    perceive_s = time.perf_counter() - t0

    true_boxes = np.concatenate([np.asarray(scenes.box_min), np.asarray(scenes.box_max)], -1)
    boxes, present = np.asarray(boxes), np.asarray(present)
    found = boxes[present]
    geometry_stats = _iou_stats(found, true_boxes[present])

    # Grounding answers from the recovered boxes, through a tokenizer trained on the corpus.
    prompts, answers, targets = [], [], []
    for s, names in enumerate(colour_names):
        for k, colour in enumerate(names):
            if not present[s, k]:
                continue
            noun = f"the {colour} block"
            template = _TEMPLATES[(s + k) % len(_TEMPLATES)]
            prompts.append(template.format(obj=tokens.encode_object(noun).text))
            answers.append(tokens.encode_object(noun, boxes[s, k], cfg.workspace).text)
            targets.append(true_boxes[s, k])
    tokenizer = cfg.tokenizer.train(prompts + answers, out / "tokenizer")
    ids, mask = tokenizer.encode_batch(answers, max_len=cfg.max_answer_tokens)
    parsed = [tokens.parse_objects(text, cfg.workspace) for text in tokenizer.decode_batch(ids)]
    failures = [p.error for p in parsed if not p.ok or len(p.value) != 1]
    decoded = np.stack([p.value[0].box for p in parsed if p.ok and len(p.value) == 1])
    kept = np.asarray([p.ok and len(p.value) == 1 for p in parsed])
    token_stats = _iou_stats(decoded, np.asarray(targets)[kept])

    results = {
        "config": cfg.__class__.__name__,
        "scenes": cfg.num_scenes,
        "objects": int(present.size),
        "objects_visible": int(present.sum()),
        "views": len(_EYES),
        "image": [cfg.height, cfg.width],
        "points_per_scene": cfg.num_points,
        "real_points_min": int(np.asarray(counts).min()),
        "devices": jax.device_count(),
        "backend": jax.default_backend(),
        "mesh": dict(mesh.shape),
        "perception_compile_s": compile_s,
        "perception_s": perceive_s,
        "scenes_per_s": cfg.num_scenes / perceive_s,
        "boxes_from_segmentation": geometry_stats,
        "tokenizer_vocab": tokenizer.vocab_size,
        "answer_tokens_mean": float(mask.sum(-1).mean()),
        "answer_tokens_max": int(mask.sum(-1).max()),
        "parse_failures": len(failures),
        "boxes_after_tokens": token_stats,
        "sampled_points_shape": list(points.shape),
    }
    write_json(out / "results.json", results)
    return results


def _print_table(r: dict) -> None:
    g, t = r["boxes_from_segmentation"], r["boxes_after_tokens"]
    rows = [
        (
            "scenes x objects (visible)",
            f"{r['scenes']} x {r['objects'] // r['scenes']} ({r['objects_visible']})",
        ),
        ("views, image", f"{r['views']}, {r['image'][0]}x{r['image'][1]}"),
        ("devices / mesh", f"{r['devices']} {r['backend']} / {r['mesh']}"),
        ("perception compile", f"{r['perception_compile_s']:.2f} s"),
        ("perception throughput", f"{r['scenes_per_s']:.1f} scenes/s"),
        ("points per scene (min real)", f"{r['points_per_scene']} ({r['real_points_min']})"),
        ("box IoU / Acc@25 / Acc@50", f"{g['iou']:.3f} / {g['acc25']:.3f} / {g['acc50']:.3f}"),
        ("tokenizer vocab", str(r["tokenizer_vocab"])),
        ("answer tokens mean / max", f"{r['answer_tokens_mean']:.1f} / {r['answer_tokens_max']}"),
        ("parse failures", str(r["parse_failures"])),
        ("after tokens IoU / @25 / @50", f"{t['iou']:.3f} / {t['acc25']:.3f} / {t['acc50']:.3f}"),
    ]
    width = max(len(k) for k, _ in rows)
    for key, value in rows:
        print(f"{key:<{width}}  {value}")


def main() -> None:
    enable_compilation_cache()
    cfg = cli(DemoConfig, default="demo")
    results = run(cfg)
    _print_table(results)
    print(f"wrote {cfg.out_dir}/results.json")


if __name__ == "__main__":
    main()
