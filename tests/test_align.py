"""The alignment stage: what trains (and that everything else stays bit-identical through a run),
the loss terms it logs, resume, goal-box ablation data, clear errors, and TPU lowering of its
train step. The run itself is the session's debug pipeline (`world_model_runs` in conftest)."""

import dataclasses
import json
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from vla3d_jax import configs, sharding
from vla3d_jax import tokens as tk
from vla3d_jax.data.pipeline import Loader, LoaderConfig
from vla3d_jax.models import freeze
from vla3d_jax.testing import assert_lowers
from vla3d_jax.train import align, align_model, weights
from vla3d_jax.train import checkpoint as ckpt_lib
from vla3d_jax.train import step as step_lib
from vla3d_jax.train.pretrain import load_dataset_tokenizer
from vla3d_jax.train.state import abstract_state

# The first test here builds the session's debug pipeline: every stage compiled on CPU.
pytestmark = pytest.mark.timeout(2400)


def _cfg(root, **kw) -> align.AlignConfig:
    base = configs.get_config("align_debug", align.AlignConfig)
    runs = {"llm_workdir": str(root / "llm"), "rgbd_workdir": str(root / "rgbd"),
            "point_workdir": str(root / "point"), "workdir": str(root / "align")}  # fmt: skip
    return dataclasses.replace(base, **(runs | kw))


def _flat(directory) -> dict[tuple[str, ...], np.ndarray]:
    return weights.flatten(ckpt_lib.restore_params_only(directory / "checkpoints"))


def _bits(x: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(x).view(np.uint8)


def test_run_logs_every_loss_term_and_describes_its_sources(world_model_runs):
    rows = [
        json.loads(x) for x in (world_model_runs / "align/metrics.jsonl").read_text().splitlines()
    ]
    train = [r for r in rows if "loss" in r]
    assert train and all(np.isfinite(r["loss"]) for r in train)
    for key in ("lm_loss", "rgbd_samples", "point_samples", "accuracy"):
        assert key in train[-1], key
    evals = [r for r in rows if "eval/loss" in r]
    assert evals and all(np.isfinite(r["eval/loss"]) for r in evals)
    for name in ("rgbd", "point"):  # a loss over no samples is left out, not logged as 0
        assert all((f"{name}_loss" in r) == (r[f"{name}_samples"] > 0) for r in train), name
        assert all(np.isfinite(r[f"eval/{name}_loss"]) for r in evals), name
    assets = ckpt_lib.restore_assets(world_model_runs / "align/checkpoints")
    assert assets["rgbd"]["kind"] == "rgbd" and assets["point"]["kind"] == "point"
    assert assets["config"]["condition"] == "projector" and assets["llm"]["config"]["model"]


def test_frozen_parameters_stay_bit_identical(world_model_runs):
    """Through the whole alignment run, only the interaction-token rows of the embedding tables,
    the projector and the LoRA adapters moved; every other weight equals its source bit for
    bit (the LLM checkpoint, the RGB-D and the point goal checkpoints)."""
    aligned = _flat(world_model_runs / "align")
    sources = {"llm": _flat(world_model_runs / "llm"), "rgbd": _flat(world_model_runs / "rgbd"),
               "point": _flat(world_model_runs / "point")}  # fmt: skip
    tok = load_dataset_tokenizer(_data(world_model_runs))
    new = np.zeros(aligned[("t5", "shared", "embedding")].shape[0], bool)
    new[tok.first_special_id : tok.first_special_id + len(tk.special_tokens())] = True
    tables = {("t5", "shared", "embedding"): 0, ("t5", "lm_head", "kernel"): 1}
    seen = {"frozen": 0, "projector": 0, "lora": 0}
    for key, value in aligned.items():
        if key[0] == "projector":
            seen["projector"] += 1
            continue
        if key[-1] in ("lora_a", "lora_b"):
            seen["lora"] += 1
            continue
        if key[0] in ("rgbd", "point"):
            src = sources[key[0]][tuple(k for k in key[1:] if k != "base")]
        else:
            src = sources["llm"][key]
        if key in tables:
            rows = np.moveaxis(value, tables[key], 0)
            before = np.moveaxis(src, tables[key], 0)
            np.testing.assert_array_equal(_bits(rows[~new]), _bits(before[~new]))
            assert not np.array_equal(rows[new], before[new]), f"{key}: new-token rows never moved"
        else:
            assert np.array_equal(_bits(value), _bits(src)), f"{'/'.join(key)} changed"
            seen["frozen"] += 1
    assert seen["projector"] and seen["lora"] and seen["frozen"] > 100


def test_trainable_mask_follows_the_ablation_switches(world_model_runs):
    src = align.load_sources(_cfg(world_model_runs))

    def mask(condition, rank):
        fn = align.model_factory(_cfg(world_model_runs, lora_rank=rank), src.vcfg, src.rgbd_cfg,
                                 src.point_cfg)  # fmt: skip
        _, params, _ = nnx.split(nnx.eval_shape(lambda: fn(nnx.Rngs(0))), nnx.Param, ...)
        m = align_model.trainable_mask(params, condition, rank)
        paths = jax.tree_util.tree_leaves_with_path(m)
        return {weights.param_names(p) for p, on in paths if on}

    on = mask("projector", 2)
    assert ("t5", "shared", "embedding") in on and ("t5", "lm_head", "kernel") in on
    assert any(k[0] == "projector" for k in on)
    assert any(k[0] == "rgbd" and k[-1] == "lora_b" for k in on)
    assert any(k[0] == "point" and k[-1] == "lora_b" for k in on)
    assert all(k[0] == "projector" or k[-1] in ("lora_a", "lora_b") or k[0] == "t5" for k in on)
    text = mask("text", 2)
    assert not any(k[0] == "projector" for k in text)
    assert not any(k[-1].startswith("lora") for k in mask("projector", 0))


def test_resume_continues_the_run(world_model_runs, tmp_path):
    workdir = tmp_path / "align"
    shutil.copytree(world_model_runs / "align", workdir)
    cfg = _cfg(world_model_runs, workdir=str(workdir), data=(str(_data(world_model_runs)),))
    loop = dataclasses.replace(cfg.loop, num_steps=3, eval_every=0, progress=False)
    align.run_align(dataclasses.replace(cfg, loop=loop, resume=True))
    assert ckpt_lib.Checkpointer(workdir / "checkpoints").all_steps()[-1] == 3
    steps = [json.loads(x)["step"] for x in (workdir / "metrics.jsonl").read_text().splitlines()]
    assert steps[-1] == 3 and steps.count(3) >= 1 and 2 in steps


def _data(root):
    return ckpt_lib.restore_assets(root / "align/checkpoints")["data"][0]


def test_goal_box_modes_of_the_loader(tiny_dataset):
    data, _ = tiny_dataset
    tok = load_dataset_tokenizer(data)
    texts = {}
    for mode in ("stored", "prompt", "none"):
        cfg = LoaderConfig(batch_size=4, families=("image_goal", "pcd_goal"), read_threads=1,
                           goal_boxes=mode, num_epochs=1)  # fmt: skip
        batch = next(Loader([data], "train", cfg, tok))
        texts[mode] = (tok.decode_batch(batch["prompt_ids"]), tok.decode_batch(batch["answer_ids"]))
    stored_p, stored_a = texts["stored"]
    assert any("<loc" in a for a in stored_a) and not any("<loc" in p for p in stored_p)
    assert not any("<loc" in a for a in texts["none"][1])
    assert all(
        ("<obj>" in a) == ("<obj>" in b) for a, b in zip(texts["none"][1], stored_a, strict=True)
    )
    for prompt, answer in zip(*texts["prompt"], strict=True):
        assert answer in stored_a
        if "<loc" in answer:  # the grounded instruction, boxes and all, is in the prompt
            boxes = [t for t in answer.split("<") if t.startswith("loc")]
            assert all(f"<{b.split('>')[0]}>" in prompt for b in boxes)


def test_missing_or_swapped_runs_are_clear_errors(world_model_runs, tmp_path):
    with pytest.raises(FileNotFoundError, match="llm_workdir"):
        align.run_align(_cfg(world_model_runs, llm_workdir=str(tmp_path / "none")))
    swapped = _cfg(world_model_runs, rgbd_workdir=str(world_model_runs / "point"))
    with pytest.raises(ValueError, match="swap"):
        align.load_sources(swapped)
    # Longer prompts than the goal models' text conditioning reads: refused for a "text" run
    # only (a projector run, e.g. with boxes in its goal prompts, never feeds them there).
    src = align.load_sources(_cfg(world_model_runs))
    longer = src.rgbd_cfg.text.max_len + 8
    loader = dataclasses.replace(_cfg(world_model_runs).loader, max_prompt_tokens=longer)
    align.load_sources(_cfg(world_model_runs, loader=loader))
    with pytest.raises(ValueError, match=f"max_prompt_tokens={longer} exceeds the rgbd_workdir"):
        align.load_sources(_cfg(world_model_runs, loader=loader, condition="text"))
    with pytest.raises(ValueError, match="condition"):
        align.AlignConfig(condition="clip")
    with pytest.raises(ValueError, match="goal_boxes"):
        align.AlignConfig(goal_boxes="maybe")


def test_alignment_step_lowers_for_tpu(world_model_runs, tiny_dataset):
    cfg = _cfg(world_model_runs)
    src = align.load_sources(cfg)
    model_fn = align.model_factory(cfg, src.vcfg, src.rgbd_cfg, src.point_cfg)
    optimizer = align_model.make_align_optimizer(cfg.optimizer, src.vcfg, "projector", 2)
    mesh = sharding.make_mesh(cfg.mesh)
    graphdef, abstract, _ = abstract_state(model_fn, optimizer, mesh, jax.random.key(0))
    plain = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), abstract)
    batch = next(Loader([tiny_dataset[0]], "train", cfg.loader_config, src.tokenizer))
    spec = {k: jax.ShapeDtypeStruct(np.shape(v), np.asarray(v).dtype) for k, v in batch.items()}

    def loss_fn(model, batch, rng):
        return align_model.align_loss(model, batch, rng)

    step = step_lib.make_train_step(graphdef, optimizer, loss_fn)
    key = jax.ShapeDtypeStruct((), jax.random.key(0).dtype)
    assert_lowers(step, plain, spec, key)


def test_loss_traces_under_both_conditions(world_model_runs, tiny_dataset):
    """The "text" ablation (the diffusion models' own text conditioning) and the projector give
    the same loss terms; traced abstractly (no compile)."""
    cfg = _cfg(world_model_runs)
    src = align.load_sources(cfg)
    model_fn = align.model_factory(cfg, src.vcfg, src.rgbd_cfg, src.point_cfg)
    graphdef, params, rest = nnx.split(
        nnx.eval_shape(lambda: model_fn(nnx.Rngs(0))), nnx.Param, ...
    )
    batch = next(Loader([tiny_dataset[0]], "train", cfg.loader_config, src.tokenizer))
    for condition in ("projector", "text"):

        def fn(params, batch, rng, condition=condition):
            model = nnx.merge(graphdef, params, rest)
            return align_model.align_loss(model, batch, rng, condition=condition)

        loss, metrics = jax.eval_shape(fn, params, batch, jax.random.key(0))
        assert loss.shape == () and {"lm_loss", "rgbd_loss", "point_loss"} <= set(metrics)


def test_token_rows_transformation_only_moves_new_rows():
    """`keep_token_rows` after AdamW: a step on random gradients moves only interaction rows."""
    from vla3d_jax.models.vla import VLAConfig
    from vla3d_jax.train.optimizer import OptimizerConfig

    vcfg = VLAConfig.debug()
    params = {"t5": {"shared": {"embedding": jnp.ones((vcfg.t5.vocab_size, 4))},
                     "lm_head": {"kernel": jnp.ones((4, vcfg.t5.vocab_size))},
                     "body": {"kernel": jnp.ones((4, 4))}},
              "projector": {"kernel": jnp.ones((4, 4))}}  # fmt: skip
    opt = align_model.make_align_optimizer(OptimizerConfig(warmup_steps=0, total_steps=5), vcfg,
                                           "projector", 0)  # fmt: skip
    grads = jax.tree.map(lambda x: jnp.full(x.shape, 0.5), params)
    updates, _ = opt.tx.update(grads, opt.init(params), params)
    ids = freeze.new_token_ids(vcfg)
    emb, head = np.asarray(updates["t5"]["shared"]["embedding"]), np.asarray(
        updates["t5"]["lm_head"]["kernel"])  # fmt: skip
    assert np.all(emb[ids] != 0) and not np.any(np.delete(emb, ids, axis=0))
    assert np.all(head[:, ids] != 0) and not np.any(np.delete(head, ids, axis=1))
    assert not np.any(np.asarray(updates["t5"]["body"]["kernel"]))
    assert np.all(np.asarray(updates["projector"]["kernel"]) != 0)
