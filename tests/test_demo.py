"""The end-to-end demo on its debug config, and the run-directory rules it relies on."""

import dataclasses
import json

import numpy as np
import pytest

from experiments import demo
from vla3d_jax import synthetic
from vla3d_jax.configs import get_config
from vla3d_jax.runtime import prepare_run_dir


def test_demo_debug_recovers_boxes_through_tokens(tmp_path):
    cfg = dataclasses.replace(get_config("demo_debug"), out_dir=str(tmp_path / "run"))
    results = demo.run(cfg)
    assert results["parse_failures"] == 0
    assert results["objects_visible"] == results["objects"]
    # Two views see every box from above and two sides: the visible AABB is most of the box.
    assert results["boxes_from_segmentation"]["acc25"] == 1.0
    assert results["boxes_from_segmentation"]["iou"] > 0.6
    # <loc> quantisation costs a little IoU, never most of it.
    after = results["boxes_after_tokens"]["iou"]
    assert 0.8 * results["boxes_from_segmentation"]["iou"] < after <= 1.0
    assert results["sampled_points_shape"] == [cfg.num_scenes, cfg.num_points, 3]
    saved = json.loads((tmp_path / "run" / "results.json").read_text())
    assert saved == results
    assert (tmp_path / "run" / "tokenizer" / "spiece.model").is_file()
    with pytest.raises(FileExistsError, match="--overwrite"):
        demo.run(cfg)


def test_prepare_run_dir_rules(tmp_path):
    run = prepare_run_dir(tmp_path / "a")
    assert run.is_dir()
    prepare_run_dir(run)  # empty: fine
    (run / "x").write_text("1")
    with pytest.raises(FileExistsError, match="already holds files"):
        prepare_run_dir(run)
    assert prepare_run_dir(run, resume=True) == run and (run / "x").read_text() == "1"
    (tmp_path / "f").write_text("")
    with pytest.raises(FileExistsError, match="not a directory"):
        prepare_run_dir(tmp_path / "f", overwrite=True)


def test_random_scenes_are_deterministic_and_disjoint():
    a, names_a = synthetic.random_scenes(np.random.default_rng(3), 5, 4)
    b, names_b = synthetic.random_scenes(np.random.default_rng(3), 5, 4)
    assert names_a == names_b
    np.testing.assert_array_equal(a.box_min, b.box_min)
    lo, hi = np.asarray(a.box_min), np.asarray(a.box_max)
    assert lo.shape == (5, 4, 3)
    for s in range(5):
        assert len(set(names_a[s])) == 4
        for i in range(4):
            for j in range(i + 1, 4):
                overlap = np.minimum(hi[s, i], hi[s, j]) - np.maximum(lo[s, i], lo[s, j])
                assert np.any(overlap[:2] <= 0), f"scene {s}: boxes {i} and {j} overlap"
    with pytest.raises(ValueError, match="exceeds the 8 colours"):
        synthetic.random_scenes(np.random.default_rng(0), 1, 9)
