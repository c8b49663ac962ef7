"""The pretraining stage on the tiny generated dataset: the loss falls on CPU, the checkpoint
describes itself, and a run refuses an existing workdir."""

import dataclasses
import json

import numpy as np
import pytest

from experiments import pretrain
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
    results = report["results"]
    assert "localization" in results and 0.0 <= results["localization"]["IoU"] <= 100.0
    assert results["localization"]["parse_failures"] == 0  # constrained decoding
    for fam in ("key_actions", "dense_actions"):
        if fam in results:
            assert results[fam]["parse_failures"] == 0
    assert "| family | n | BLEU-1" in report["table"]
