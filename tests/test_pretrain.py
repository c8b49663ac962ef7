"""The pretraining stage on the tiny generated dataset: the loss falls on CPU, the checkpoint
describes itself, and a run refuses an existing workdir."""

import dataclasses
import json
import shutil

import numpy as np
import pytest

from experiments import pretrain
from vla3d_jax.data.shards import INFO
from vla3d_jax.data.sim import SIM_WORKSPACE
from vla3d_jax.tokens import BoxBounds
from vla3d_jax.train.pretrain import model_from_checkpoint


@pytest.fixture(scope="module")
def run(tiny_dataset, tmp_path_factory):
    data, _ = tiny_dataset
    workdir = tmp_path_factory.mktemp("pretrain") / "run"
    args = ["--config", "pretrain_debug", "--data", str(data), "--workdir", str(workdir)]
    final = pretrain.main(args)
    return workdir, final, args


def test_loss_falls_and_eval_runs(run):
    workdir, final, _ = run
    rows = [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines()]
    losses = [r["loss"] for r in rows if "loss" in r]
    assert np.isfinite(losses).all()
    assert np.mean(losses[-2:]) < 0.75 * np.mean(losses[:2])
    assert np.isfinite(final["eval/loss"])


def test_checkpoint_describes_itself(run):
    workdir, _, _ = run
    vcfg, tokenizer, params, assets = model_from_checkpoint(workdir)
    assert vcfg.t5.vocab_size >= tokenizer.vocab_size
    assert assets["dataset_statistics"][0]["actions"]["count"] > 0
    assert "action_bounds" in assets and params
    assert vcfg.encoder.sampler == assets["config"]["sampler"] == "fps"
    # The encoder's voxel grid (and the head's cells) cover the dataset's workspace.
    assert vcfg.encoder.bounds == SIM_WORKSPACE == BoxBounds(**assets["box_bounds"])


def test_datasets_of_another_workspace_are_refused(run, tiny_dataset, tmp_path):
    data, _ = tiny_dataset
    other = tmp_path / "other"
    shutil.copytree(data, other)
    info = json.loads((other / INFO).read_text())
    info["config"]["templates"]["box_bounds"] = {"lo": [-0.5, -0.5, 0.0], "hi": [0.5, 0.5, 1.0]}
    (other / INFO).write_text(json.dumps(info))
    args = ["--config", "pretrain_debug", "--workdir", str(tmp_path / "w")]
    with pytest.raises(ValueError, match=r"other: its workspace \(templates.box_bounds\)"):
        pretrain.main([*args, "--data", str(data), str(other)])


def test_run_config_keeps_the_point_sampler(run):
    from vla3d_jax.train.pretrain import PretrainConfig, run_config

    workdir, _, _ = run
    stored = model_from_checkpoint(workdir)[3]["config"]
    assert run_config({**stored, "sampler": "voxel"}).sampler == "voxel"
    older = {k: v for k, v in stored.items() if k != "sampler"}  # saved before the field
    assert run_config(older).sampler == "fps"
    with pytest.raises(ValueError, match="PretrainConfig.sampler must be one of"):
        dataclasses.replace(PretrainConfig(), sampler="random")


def test_refuses_existing_workdir(run):
    _, _, args = run
    with pytest.raises(FileExistsError, match="--resume"):
        pretrain.main(args)


def test_unknown_preset_is_a_clear_error():
    from vla3d_jax.train.pretrain import PretrainConfig

    with pytest.raises(ValueError, match="PretrainConfig.model"):
        dataclasses.replace(PretrainConfig(), model="huge")


def test_offline_evaluation_scores_every_family(run):
    from vla3d_jax.eval.offline import OfflineConfig, evaluate_offline

    workdir, _, _ = run
    cfg = OfflineConfig(
        str(workdir), max_samples=16, batch_size=8, max_len=40, text_backend="python"
    )
    report = evaluate_offline(cfg)
    saved = sorted(int(p.name) for p in (workdir / "checkpoints").iterdir() if p.name.isdigit())
    assert report["config"]["step"] == saved[-1]  # the latest, by default
    results = report["results"]
    assert "localization" in results and 0.0 <= results["localization"]["IoU"] <= 100.0
    assert results["localization"]["parse_failures"] == 0  # constrained decoding
    for fam in ("key_actions", "dense_actions"):
        if fam in results:
            assert results[fam]["parse_failures"] == 0
    assert "| family | n | BLEU-1" in report["table"]
    samples = report["samples"]
    assert set(samples) == set(results) and sum(len(v) for v in samples.values()) == 16
    for fam, rows in samples.items():
        assert len(rows) == results[fam]["n"] or fam == "localization"
        assert all(isinstance(r["prediction"], str) and r["reference"] for r in rows)


def test_offline_evaluation_refuses_an_unsaved_step(run):
    from vla3d_jax.eval.offline import OfflineConfig, evaluate_offline

    workdir, _, _ = run
    with pytest.raises(FileNotFoundError, match="no checkpoint at step 7"):
        evaluate_offline(OfflineConfig(str(workdir), step=7))


def test_export_from_checkpoint_runs(run, tiny_dataset, tmp_path):
    from experiments import export
    from vla3d_jax.data.pipeline import dataset_info
    from vla3d_jax.export.artifact import load_exported

    workdir, _, _ = run
    out = tmp_path / "artifact"
    args = ["--checkpoint", str(workdir), "--out", str(out), "--policy.max-units", "2"]
    manifest = export.main([*args, "--policy.max-prompt-tokens", "48"])
    h, w = dataset_info(tiny_dataset[0])["features"]["image_size"]
    assert [s["shape"] for s in manifest["inputs"] if s["name"] == "rgb/front"] == [["b", h, w, 3]]
    rng = np.random.default_rng(0)
    obs = {}
    for v in manifest["views"]:
        obs[f"rgb/{v}"] = rng.integers(0, 256, (1, h, w, 3)).astype(np.uint8)
        obs[f"depth/{v}"] = np.full((1, h, w), 0.8, np.float32)
        obs[f"K/{v}"] = np.array([[[w, 0, w / 2], [0, w, h / 2], [0, 0, 1]]], np.float32)
        obs[f"cam2world/{v}"] = np.eye(4, dtype=np.float32)[None]
    actions, valid = load_exported(out)(obs, ["pull the handle to open the drawer"])
    assert np.asarray(actions).shape == (1, 2, 7) and np.isfinite(np.asarray(actions)).all()
