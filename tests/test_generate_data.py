"""Synthetic data generation end to end on a tiny config: determinism, resume after an
interrupt, refusals, and the Grain loader on the result (8 fake devices). One recording program
is compiled for the whole module (the recorder is shared per config)."""

import dataclasses
import json
import multiprocessing
import os
import shutil
import signal
import time

import jax
import numpy as np
import pytest
from conftest import TINY_DATA_ARGS as ARGS

from experiments import generate_data
from vla3d_jax.data import generate as gen
from vla3d_jax.data import shards
from vla3d_jax.data.pipeline import Loader, LoaderConfig, dataset_info, family_rows
from vla3d_jax.sharding import MeshConfig, make_mesh
from vla3d_jax.tokenizer import Tokenizer, TokenizerConfig
from vla3d_jax.tokens import BoxBounds, parse_box


def _files(d):
    return {p.name: p.read_bytes() for p in sorted(d.iterdir()) if p.suffix == ".array_record"}


@pytest.fixture(scope="module")
def first(tiny_dataset):
    return tiny_dataset


def test_generates_a_dataset(first):
    out, info = first
    assert info["episodes"]["kept"] == 4 and info["episodes"]["failed"] == 0
    assert info["tasks"] == {"open_drawer": 2, "turn_on_led": 2}
    assert sum(info["num_records"].values()) == sum(info["families"].values()) > 0
    assert set(info["families"]) == set(gen.FAMILIES)
    # The sim workspace and action bounds hold the whole table: nothing is cut.
    assert info["clipped"] == {"action_steps": 0, "boxes_at_bounds": 0}
    stats = info["statistics"]["actions"]
    assert len(stats["mean"]) == 7 and 0.0 <= stats["mean"][6] <= 1.0
    assert (out / "tokenizer").is_dir() and (out / shards.MANIFEST).exists()
    for split, files in info["shards"].items():
        for name in files:
            for rec in shards.read_records(out / name):
                meta = shards.decode_sample(rec)["meta"]
                assert meta["split"] == split
                if meta["family"] == "localization":
                    assert parse_box(meta["answer"]).ok


def test_rerun_gives_the_same_bytes(first, tmp_path):
    """Also with another number of annotation threads than the first run's default."""
    out, info = first
    threads = 1 if gen.GenerateConfig().host_threads > 1 else 3
    generate_data.main([*ARGS, "--out", str(tmp_path / "b"), "--host-threads", str(threads)])
    info2 = dataset_info(tmp_path / "b")
    assert _files(tmp_path / "b") == _files(out)
    assert info2["shards"] == info["shards"] and info2["statistics"] == info["statistics"]


def test_resume_after_interrupt_loses_and_duplicates_nothing(first, tmp_path, monkeypatch):
    out, _ = first
    real = gen._batch

    def crash_on_second(cfg, annotator, out_, b, episodes, counts):
        if b == 1:
            (out_ / "train-00001.array_record.tmp").write_bytes(b"half a shard")
            raise KeyboardInterrupt
        return real(cfg, annotator, out_, b, episodes, counts)

    monkeypatch.setattr(gen, "_batch", crash_on_second)
    c = tmp_path / "c"
    with pytest.raises(KeyboardInterrupt):
        generate_data.main([*ARGS, "--out", str(c)])
    manifest = json.loads((c / shards.MANIFEST).read_text())
    assert [e["batch"] for e in manifest["shards"]] == [0] and not (c / shards.INFO).exists()
    monkeypatch.setattr(gen, "_batch", real)
    generate_data.main([*ARGS, "--out", str(c), "--resume"])
    assert _files(c) == _files(out) and not list(c.glob("*.tmp"))


def test_refuses_existing_dir_and_changed_config(first):
    out, _ = first
    with pytest.raises(FileExistsError, match="--resume"):
        generate_data.main([*ARGS, "--out", str(out)])
    with pytest.raises(ValueError, match="different configuration"):
        generate_data.main([*ARGS, "--out", str(out), "--resume", "--seed", "5"])


def test_loader_batches_sharded_and_resumable(first):
    out, info = first
    tok = Tokenizer.load(out / "tokenizer")
    mesh = make_mesh(MeshConfig(data=8, fsdp=1))
    cfg = LoaderConfig(batch_size=8, read_threads=1)
    loader = Loader([out], "train", cfg, tok, mesh)
    batch = next(loader)
    assert batch["rgb"].shape == (8, 2, 2, 32, 40, 3) and batch["rgb"].dtype == np.uint8
    assert batch["start_xyz"].shape == (8, 128, 3)
    assert len(batch["prompt_ids"].sharding.device_set) == 8
    assert jax.device_get(batch["scene_valid"])[:, 0].all()
    state = loader.get_state()
    nxt = jax.device_get(next(loader))
    loader.set_state(state)
    again = jax.device_get(next(loader))
    for k in nxt:
        np.testing.assert_array_equal(nxt[k], again[k])
    only = Loader([out], "train", LoaderConfig(batch_size=4, families=("localization",)), tok)
    assert (np.asarray(next(only)["mode"]) == 1).all()
    # A text longer than the loader's limit names the record, the field and the flag.
    short = LoaderConfig(batch_size=4, max_prompt_tokens=4, read_threads=1)
    want = r"record of episode .*its prompt is longer than LoaderConfig.max_prompt_tokens=4 "
    with pytest.raises(ValueError, match=want + r".*--loader.max-prompt-tokens"):
        next(Loader([out], "train", short, tok))


def test_loader_workers_resume_exactly_and_refuse_another_count(first):
    out, _ = first
    tok = Tokenizer.load(out / "tokenizer")
    cfg = LoaderConfig(batch_size=4, read_threads=1, workers=2)
    with Loader([out], "train", cfg, tok) as loader:
        first_batch = next(loader)
        assert type(first_batch["rgb"]) is np.ndarray  # copied out of shared memory
        state = loader.get_state()
        assert json.loads(json.dumps(state)) == state and state["workers"] == 2
        nxt = next(loader)
        loader.set_state(state)
        again = next(loader)
        # A SIGINT reaches the workers too (Ctrl-C signals the process group): they leave it
        # to this process, which decides when to stop, so the loader keeps giving batches.
        for child in multiprocessing.active_children():
            os.kill(child.pid, signal.SIGINT)
        time.sleep(0.5)
        assert all(child.is_alive() for child in multiprocessing.active_children())
        for _ in range(4):
            next(loader)
    for k in nxt:
        np.testing.assert_array_equal(nxt[k], again[k])
    # The workers' batches are records of the split (in another order than one process's).
    once = LoaderConfig(batch_size=1, read_threads=1, num_epochs=1)
    with Loader([out], "train", once, tok) as single:
        answers = {tuple(b["answer_ids"][0]) for b in single}
        with pytest.raises(ValueError, match="workers=2.*workers=0"):
            single.set_state(state)  # a state of the 2-worker loader
    assert {tuple(r) for b in (first_batch, nxt) for r in b["answer_ids"]} <= answers
    with pytest.raises(ValueError, match="LoaderConfig.workers must be >= 0"):
        LoaderConfig(workers=-1)


def test_bench_data_times_the_loader_of_an_existing_dataset(first, capsys):
    from experiments import bench

    out, _ = first
    before = _files(out)
    loader = LoaderConfig(batch_size=4, read_threads=1, goal_fields=False)
    result = bench.bench_data(bench.DataBench(data=str(out), loader=loader, loader_batches=2))
    assert result["loader_samples_per_s"] > 0 and "episodes_per_s" not in result
    assert result["config"]["loader"]["goal_fields"] is False
    assert "goal fields off" in capsys.readouterr().out
    assert _files(out) == before  # read, never rewritten or removed


def test_family_index_picks_the_records_a_family_scan_finds(first, tmp_path):
    out, info = first
    tok = Tokenizer.load(out / "tokenizer")
    for split, files in info["shards"].items():
        metas = [
            shards.decode_sample(rec)["meta"]["family"]
            for name in files
            for rec in shards.read_records(out / name)
        ]
        for families in [("localization",), ("image_goal", "pcd_goal"), tuple(gen.FAMILIES)]:
            want = [i for i, f in enumerate(metas) if f in families]
            if want:
                rows = family_rows(out, info, split, families, len(metas))
                np.testing.assert_array_equal(rows, want)
            else:
                with pytest.raises(ValueError, match="no records of families"):
                    family_rows(out, info, split, families, len(metas))
    # A dataset written before shards carried the index still loads, through the meta filter.
    old = tmp_path / "old"
    old.mkdir()
    for name in [n for files in info["shards"].values() for n in files]:
        (old / name).symlink_to(out / name)
    legacy = {k: v for k, v in info.items() if k != "family_index"}
    (old / shards.INFO).write_text(json.dumps(legacy))
    only = Loader([old], "train", LoaderConfig(batch_size=4, families=("localization",)), tok)
    assert (np.asarray(next(only)["mode"]) == 1).all()
    repeat = LoaderConfig(batch_size=4, family_repeats=(("localization", 2),))
    with pytest.raises(ValueError, match="family_repeats needs the dataset's family_index"):
        Loader([old], "train", repeat, tok)
    assert (
        family_rows(old, legacy, "train", ("localization",), legacy["num_records"]["train"]) is None
    )


def test_family_repeats_read_a_family_n_times_per_epoch_in_training_only(first):
    out, info = first
    tok = Tokenizer.load(out / "tokenizer")
    metas = [
        shards.decode_sample(rec)["meta"]["family"]
        for name in info["shards"]["train"]
        for rec in shards.read_records(out / name)
    ]
    rows = family_rows(out, info, "train", gen.FAMILIES, len(metas), {"task_caption": 3})
    want = [i for i, f in enumerate(metas) for _ in range(3 if f == "task_caption" else 1)]
    np.testing.assert_array_equal(rows, want)

    def family_counts(split, cfg):
        counts = {}
        for batch in Loader([out], split, cfg, tok):
            for f in np.asarray(batch["family"]):
                counts[gen.FAMILIES[f]] = counts.get(gen.FAMILIES[f], 0) + 1
        return counts

    cfg = LoaderConfig(batch_size=1, num_epochs=1, goal_fields=False, read_threads=1)
    weighted = dataclasses.replace(cfg, family_repeats=(("task_caption", 3),))
    plain, more = family_counts("train", cfg), family_counts("train", weighted)
    assert more["task_caption"] == 3 * plain["task_caption"] > 0
    assert {k: v for k, v in more.items() if k != "task_caption"} == {
        k: v for k, v in plain.items() if k != "task_caption"
    }
    assert family_counts("val", weighted) == family_counts("val", cfg)
    with pytest.raises(ValueError, match="family_repeats"):
        LoaderConfig(family_repeats=(("task_caption", 0),))
    with pytest.raises(ValueError, match="family_repeats"):
        LoaderConfig(family_repeats=(("captions", 2),))


def test_family_index_errors_name_the_file_and_the_families(tmp_path):
    info = {
        "shards": {"train": ["train-00000.array_record"]},
        "families": {"localization": 2},
        "family_index": {"train": [{"names": ["localization"], "rows": [0, 0]}]},
    }
    with pytest.raises(ValueError, match=r"no records of families \['pcd_goal'\]"):
        family_rows(tmp_path, info, "train", ("pcd_goal",), 2)
    with pytest.raises(shards.ShardError, match="covers 2 records, but the shards hold 3"):
        family_rows(tmp_path, info, "train", ("localization",), 3)
    info["family_index"]["train"] = []
    with pytest.raises(shards.ShardError, match="dataset_info.json family_index"):
        family_rows(tmp_path, info, "train", ("localization",), 2)


def test_clouds_and_boxes_must_share_one_workspace():
    other = dataclasses.replace(gen.GenerateConfig().annotate, bounds=BoxBounds())
    with pytest.raises(ValueError, match="annotate.bounds and templates.box_bounds must be"):
        dataclasses.replace(gen.GenerateConfig(), annotate=other)


def test_a_dataset_can_reuse_another_datasets_tokenizer(first, tmp_path):
    out, info = first
    files = {split: list(names) for split, names in info["shards"].items()}
    copy = tmp_path / "copy"
    copy.mkdir()
    for names in files.values():
        for name in names:
            shutil.copy(out / name, copy / name)
    cfg = dataclasses.replace(gen.GenerateConfig(), tokenizer_from=str(out))
    reused = gen._tokenizer(cfg, copy, files)
    assert reused.to_bytes() == Tokenizer.load(copy / "tokenizer").to_bytes()
    assert reused.to_bytes() == Tokenizer.load(out / "tokenizer").to_bytes()
    # A vocabulary without the pieces of this text is refused, naming the text (every
    # tokenizer trained with the default config holds printable ASCII, this one does not).
    poor = tmp_path / "poor"
    TokenizerConfig(hard_vocab_limit=False, required_chars="").train(
        ["a a", "b a"], poor / "tokenizer"
    )
    cfg = dataclasses.replace(cfg, tokenizer_from=str(poor))
    with pytest.raises(ValueError, match="its tokenizer has no pieces for part of the train text"):
        gen._tokenizer(cfg, copy, files)
    with pytest.raises(FileNotFoundError, match="no tokenizer/ directory"):
        gen._tokenizer(dataclasses.replace(cfg, tokenizer_from=str(tmp_path)), copy, files)


def test_clipped_counts_name_what_the_bounds_cut():
    bounds, actions_b = BoxBounds(), gen.SIM_ACTION_BOUNDS
    actions = np.zeros((4, 7), np.float32)
    actions[:, :3] = [[0.2, 0.0, 0.1], [0.95, 0.0, 0.1], [0.2, -0.8, 0.1], [0.2, 0.0, 0.5]]
    boxes = np.array(
        [
            [
                [0.1, 0.1, 0.0, 0.2, 0.2, 0.1],
                [0.4, 0.1, 0.0, 0.5, 0.2, 0.1],
            ],  # on the floor; at x hi
            [[0.1, 0.1, 0.0, 0.2, 0.2, 0.1], [0.6, 0.1, 0.0, 0.7, 0.2, 0.1]],  # the second unseen
        ],
        np.float32,
    )
    present = np.array([[True, True], [True, False]])
    got = gen.clipped_counts(actions, boxes, present, actions_b, bounds)
    assert got == {"action_steps": 2, "boxes_at_bounds": 1}
