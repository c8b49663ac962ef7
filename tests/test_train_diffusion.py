"""The diffusion stage on the tiny generated dataset: the autoencoder, the RGB-D and the point goal
models of the session's debug pipeline (`world_model_runs`, trained through
`experiments.train_diffusion`), checkpoints describe themselves and resume, a LoRA run moves only
its adapters, the held-out report carries the copy baseline, and the train steps and samplers
lower for TPU."""

import dataclasses
import json
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from experiments import train_diffusion
from vla3d_jax import configs, sharding
from vla3d_jax.models import lora
from vla3d_jax.models.diffusion.goal import PointGoalModel, RGBDGoalModel
from vla3d_jax.models.diffusion.vae import AutoencoderKL
from vla3d_jax.testing import assert_lowers
from vla3d_jax.train import checkpoint as ckpt_lib
from vla3d_jax.train import diffusion, diffusion_eval, weights
from vla3d_jax.train import step as step_lib
from vla3d_jax.train.pretrain import load_dataset_tokenizer
from vla3d_jax.train.state import abstract_state

# The first test may build the session's debug pipeline: every stage compiled on CPU.
pytestmark = pytest.mark.timeout(2400)
STEPS = 2  # what `world_model_runs` trains each stage


def _args(data, root, kind: str, steps: int = STEPS) -> list[str]:
    """The world-model debug pipeline's arguments for one stage."""
    args = ["--config", f"diffusion_{kind}_debug", "--data", str(data),
            "--workdir", str(root / kind), "--loop.no-progress",
            "--loop.num-steps", str(steps), "--loop.eval-every", "0"]  # fmt: skip
    return args + (["--vae-workdir", str(root / "vae")] if kind == "rgbd" else [])


def _final_metrics(workdir) -> dict:
    """Everything the run logged at its last step (train and held-out rows merged)."""
    rows = [json.loads(x) for x in (workdir / "metrics.jsonl").read_text().splitlines()]
    last = rows[-1]["step"]
    return {k: v for r in rows if r["step"] == last for k, v in r.items()}


@pytest.fixture(scope="module")
def runs(world_model_runs, tiny_dataset):
    """The session's debug runs of the autoencoder, the RGB-D and the point goal models (trained
    through `experiments.train_diffusion` with `_args`). Tests that train further copy a run."""
    root, data = world_model_runs, tiny_dataset[0]
    return root, data, {k: _final_metrics(root / k) for k in ("vae", "rgbd", "point")}


def _cfg(data, root, kind: str, **kw) -> diffusion.DiffusionConfig:
    base = configs.get_config(f"diffusion_{kind}_debug", diffusion.DiffusionConfig)
    return dataclasses.replace(base, data=(str(data),), workdir=str(root / kind), **kw)


def _flat(workdir) -> dict:
    return weights.flatten(ckpt_lib.restore_params_only(workdir / "checkpoints"))


def test_each_kind_trains_checkpoints_and_reports_the_baseline(runs):
    root, _, finals = runs
    for kind, final in finals.items():
        rows = [json.loads(x) for x in (root / kind / "metrics.jsonl").read_text().splitlines()]
        logged = [r for r in rows if r.get("loss") is not None]
        assert logged[-1]["step"] == STEPS and np.isfinite([r["loss"] for r in logged]).all()
        assert ckpt_lib.Checkpointer(root / kind / "checkpoints").latest_step() == STEPS
        for key, _, _ in diffusion_eval.ROWS[kind]:
            assert np.isfinite(final[f"eval/{key}"]) and np.isfinite(final[f"eval/{key}_copy"])
        table = diffusion_eval.report_table(kind, final)
        assert "copy initial" in table and table.count("\n") == 1 + len(diffusion_eval.ROWS[kind])
    # An untrained-looking goal model stays close to "nothing changes": the zero-initialised
    # residual head after two small steps is within a few dB of the copy baseline.
    assert abs(finals["rgbd"]["eval/psnr"] - finals["rgbd"]["eval/psnr_copy"]) < 3.0


def test_rgbd_run_froze_the_autoencoder_it_was_given(runs):
    root, _, _ = runs
    vae, rgbd = _flat(root / "vae"), _flat(root / "rgbd")
    frozen = {k[1:]: v for k, v in rgbd.items() if k[0] == "vae"}
    assert frozen.keys() == vae.keys()
    assert all(np.array_equal(frozen[k], vae[k]) for k in vae)
    assets = ckpt_lib.restore_assets(root / "rgbd" / "checkpoints")
    assert assets["sources"]["vae_workdir"] == str(root / "vae")
    assert assets["model_config"]["vae"]["scaling_factor"] == assets["sources"]["latent_scale"]


def test_resume_continues_to_the_step_count_and_refuses_a_used_workdir(runs, tmp_path, capsys):
    root, data, _ = runs
    shutil.copytree(root / "point", tmp_path / "point")
    with pytest.raises(FileExistsError, match="--resume"):
        train_diffusion.main(_args(data, tmp_path, "point"))
    capsys.readouterr()
    final = train_diffusion.main(
        _args(data, tmp_path, "point", steps=STEPS + 1) + ["--resume", "--eval-batches", "0"]
    )
    assert np.isfinite(final["loss"]) and "eval/loss" not in final
    out = capsys.readouterr().out  # no held-out table of nothing, no "loss nan"
    assert "no held-out evaluation (eval_batches 0)" in out and "nan" not in out
    assert ckpt_lib.Checkpointer(tmp_path / "point" / "checkpoints").latest_step() == STEPS + 1
    rows = [json.loads(x) for x in (tmp_path / "point" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows if r.get("loss") is not None][-2:] == [STEPS, STEPS + 1]


def test_model_from_checkpoint_round_trip(runs):
    """The checkpoint's model, evaluated as training evaluates, gives the very metrics the run
    logged (same weights, same held-out batches and keys); each kind comes back as its class."""
    root, data, finals = runs
    classes = {"vae": AutoencoderKL, "rgbd": RGBDGoalModel, "point": PointGoalModel}
    for kind, cls in classes.items():
        model, assets = diffusion.model_from_checkpoint(root / kind, step=STEPS)
        assert isinstance(model, cls) and assets["kind"] == kind
    model, _ = diffusion.model_from_checkpoint(root / "vae", step=STEPS)
    cfg = _cfg(data, root, "vae")
    batches = diffusion.HeldOut(cfg, load_dataset_tokenizer(data))
    mesh = sharding.make_mesh(cfg.mesh)
    again = diffusion_eval.evaluate(model, "vae", batches, mesh, steps=cfg.eval_steps)
    for key, value in again.items():
        np.testing.assert_allclose(value, finals["vae"][f"eval/{key}"], rtol=1e-5, atol=1e-6)


def test_sample_shapes_and_determinism(runs):
    root, data, _ = runs
    cfg = _cfg(data, root, "point")
    tok = load_dataset_tokenizer(data)
    batch = next(iter(diffusion.HeldOut(cfg, tok)()))
    keys = jnp.stack([jax.random.key(1), jax.random.key(1), jax.random.key(2)])
    for kind in ("rgbd", "point"):
        model, _ = diffusion.model_from_checkpoint(root / kind)
        graphdef, state = nnx.split(model)

        @jax.jit
        def draw(state, batch, keys, graphdef=graphdef):
            m = nnx.merge(graphdef, state)
            cond, mask = m.text_condition(batch)
            return jax.lax.map(lambda k: m.sample(batch, k, cond, mask, steps=2), keys)

        out = jax.tree.map(np.asarray, draw(state, batch, keys))
        b, h, w = batch["goal_depth"][:, 0].shape
        if kind == "rgbd":
            assert out["rgb"].shape == (3, b, h, w, 3) and out["depth"].shape == (3, b, h, w)
            assert out["rgb"].min() >= 0 and out["rgb"].max() <= 1
            varied = out["latents"]
        else:
            n = model.cfg.clouds.num_points
            assert out["cloud"].shape == (3, b, n, 6) and out["point_mask"].shape == (3, b, n)
            assert out["goal_cloud"].shape == (3, b, n, 6)
            varied = out["cloud"]
        np.testing.assert_array_equal(varied[0], varied[1])  # same key, same goals
        assert not np.array_equal(varied[0], varied[2])  # another key, other noise


def test_lora_run_moves_only_adapters(runs, tmp_path):
    root, data, _ = runs
    base = _cfg(data, root, "point")
    cfg = dataclasses.replace(
        base, workdir=str(tmp_path / "lora"), init_from=str(root / "point"), lora_rank=2,
        eval_batches=0, loop=dataclasses.replace(base.loop, num_steps=1, progress=False),
    )  # fmt: skip
    assert np.isfinite(diffusion.run_diffusion(cfg)["loss"])
    src, tuned = _flat(root / "point"), _flat(tmp_path / "lora")
    adapters = [k for k in tuned if k[-1] in ("lora_a", "lora_b")]
    assert adapters and any(np.any(tuned[k] != 0) for k in adapters if k[-1] == "lora_b")
    for key, value in tuned.items():
        if key[-1] not in ("lora_a", "lora_b"):
            original = src[tuple(k for k in key if k != "base")]
            assert np.array_equal(value.view(np.uint8), original.view(np.uint8)), key
    model, _ = diffusion.model_from_checkpoint(tmp_path / "lora")
    assert lora.adapters(model)


def test_train_steps_and_samplers_lower_for_tpu(runs):
    root, data, _ = runs
    tok = load_dataset_tokenizer(data)
    batch = next(iter(diffusion.HeldOut(_cfg(data, root, "point"), tok)()))
    spec = {k: jax.ShapeDtypeStruct(np.shape(v), np.asarray(v).dtype) for k, v in batch.items()}
    key = jax.ShapeDtypeStruct((), jax.random.key(0).dtype)
    for kind in ("vae", "rgbd", "point"):
        model, _ = diffusion.model_from_checkpoint(root / kind)
        cfg = _cfg(data, root, kind)
        optimizer = diffusion.make_optimizer(cfg.optimizer, diffusion.trainable_mask(kind, 0))
        mesh = sharding.make_mesh(cfg.mesh)
        loss = diffusion.vae_loss_fn(1e-6) if kind == "vae" else diffusion.goal_loss_fn
        graphdef, abstract, _ = abstract_state(
            lambda r, m=model: m, optimizer, mesh, jax.random.key(0)
        )
        plain = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), abstract)
        assert_lowers(step_lib.make_train_step(graphdef, optimizer, loss), plain, spec, key)
        if kind == "vae":
            continue
        graphdef, state = nnx.split(model)
        abstract_params = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), state)

        def sample(state, batch, rng, graphdef=graphdef):
            m = nnx.merge(graphdef, state)
            cond, mask = m.text_condition(batch)
            return m.sample(batch, rng, cond, mask, steps=3, guidance=2.0)

        assert_lowers(sample, abstract_params, spec, key)


def test_bad_config_values_are_clear_errors(runs, tmp_path):
    base = configs.get_config("diffusion_point_debug", diffusion.DiffusionConfig)
    captions = dataclasses.replace(base.loader, families=("task_caption",))
    bad = {
        "kind": dict(kind="video"),
        "model": dict(model="huge"),
        "lora_rank": dict(lora_rank=-1),
        "init_from": dict(lora_rank=4),  # LoRA without weights to adapt
        "vae_workdir": dict(kind="rgbd", vae_workdir=""),
        "loader.families": dict(loader=captions),
        "resume and overwrite": dict(resume=True, overwrite=True),
    }  # fmt: skip
    for field, change in bad.items():
        with pytest.raises(ValueError, match=field.split(".")[0]):
            dataclasses.replace(base, **change)
    root, data, _ = runs
    rgbd = _cfg(data, tmp_path, "rgbd", vae_workdir=str(tmp_path / "nothing"))
    with pytest.raises(FileNotFoundError, match="vae_workdir"):
        diffusion.run_diffusion(rgbd)
    with pytest.raises(ValueError, match="not an autoencoder"):
        diffusion.run_diffusion(dataclasses.replace(rgbd, vae_workdir=str(root / "point")))
    with pytest.raises(ValueError, match="init_from"):
        diffusion.run_diffusion(_cfg(data, tmp_path, "vae", init_from=str(root / "point")))
