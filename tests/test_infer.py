"""The world-model loop from the session's alignment run: instruction helpers, the loop's outputs,
the `experiments.world_model` entry point, the exported loop against the in-process one, the
rollout-policy wiring, and TPU lowering of every step."""

import dataclasses
import json
import signal

import jax
import numpy as np
import pytest
import tyro

from experiments import world_model as wm_exp
from vla3d_jax import tokens as tk
from vla3d_jax.data.sim import SIM_WORKSPACE
from vla3d_jax.eval.rollout import PolicyInput
from vla3d_jax.export.world_model import input_specs, load_exported_world_model
from vla3d_jax.infer import WorldModel, WorldModelConfig, ground, split_instruction
from vla3d_jax.testing import assert_lowers, tiny_feature_configs, write_tiny_feature_weights

# The first test here may build the session's debug pipeline: every stage compiled on CPU.
pytestmark = pytest.mark.timeout(2400)
LOOP = WorldModelConfig(goal_max_len=24, action_units=2, rgbd_steps=2, point_steps=2)
LOOP_ARGS = ["--loop.goal-max-len", "24", "--loop.action-units", "2", "--loop.rgbd-steps", "2",
             "--loop.point-steps", "2"]  # fmt: skip


def test_instruction_helpers():
    text = "press <obj> the button </obj><loc1><loc2><loc3><loc4><loc5><loc6> then <obj> it </obj>"
    plain, nouns = split_instruction(text)
    assert plain == "press the button then it" and nouns == ["the button", "it"]
    box = np.array([-0.1, 0.0, 0.0, 0.1, 0.2, 0.3], np.float32)
    grounded = ground(text, [box, None], tk.DEFAULT_BOX_BOUNDS)
    objs = tk.parse_objects(grounded).unwrap()
    np.testing.assert_allclose(objs[0].box, box, atol=0.004)
    assert objs[1].box is None and split_instruction(grounded)[0] == plain
    with pytest.raises(ValueError, match="2 object spans"):
        ground(text, [box], tk.DEFAULT_BOX_BOUNDS)


@pytest.fixture(scope="module")
def world(world_model_runs):
    return WorldModel.from_checkpoint(str(world_model_runs / "align"), LOOP)


@pytest.fixture(scope="module")
def episodes(world):
    return wm_exp.held_out_episodes(tuple(world.assets["data"]), "train", 2)


@pytest.fixture(scope="module")
def loop_out(world, episodes):
    scene = wm_exp._stack(episodes, "scene")
    return scene, world.run_loop(scene, [e["instruction"] for e in episodes], seed=3)


def test_loop_outputs(world, episodes, loop_out):
    scene, out = loop_out
    b, v = len(episodes), len(world.views)
    h, w = world.image_size
    for row, ep in enumerate(episodes):
        assert len(out["boxes"][row]) == len(split_instruction(ep["instruction"])[1])
        for box in out["boxes"][row]:
            assert np.all(box[:3] <= box[3:])  # constrained decoding: max >= min per axis
    assert out["rgb"].shape == (b, h, w, 3) and 0 <= out["rgb"].min() <= out["rgb"].max() <= 1
    assert out["depth"].shape == (b, h, w) and np.all(out["depth"] > 0)
    n = world.model.point.cfg.clouds.num_points
    assert out["cloud"].shape == (b, n, 6) and np.isfinite(out["cloud"]).all()
    goal = out["goal_scene"]
    assert goal["rgb"].shape == (b, v, h, w, 3) and goal["rgb"].dtype == np.uint8
    np.testing.assert_array_equal(goal["rgb"][:, 0], np.round(out["rgb"] * 255).astype(np.uint8))
    np.testing.assert_array_equal(goal["depth"][:, 0], out["depth"])
    assert np.isinf(goal["depth"][:, 1:]).all()  # views without an imagined goal show nothing
    np.testing.assert_array_equal(goal["cam2world"], scene["cam2world"])
    for key in ("actions", "actions_no_goal"):
        assert out[key].shape == (b, 2, 7) and np.isfinite(out[key]).all()
    assert len(out["image_text"]) == b and all(isinstance(t, str) for t in out["image_text"])


def test_experiment_writes_results(world_model_runs, world, tmp_path):
    out = tmp_path / "wm"
    args = ["--checkpoint", str(world_model_runs / "align"), "--out", str(out), "--split",
            "train", "--max-episodes", "2", "--batch-size", "2", *LOOP_ARGS]  # fmt: skip
    cfg = tyro.cli(wm_exp.WorldModelRun, args=args)
    assert cfg.loop == LOOP
    result = wm_exp.run(cfg, world)  # the loaded model: its steps are compiled already
    saved = json.loads((out / "results.json").read_text())
    assert (out / "goals.png").stat().st_size > 0
    assert saved["episodes"] == 2 and saved["protocol"]["goal_boxes"] == "stored"
    for key in ("psnr", "psnr_copy", "ssim", "ssim_copy", "chamfer_l1", "chamfer_l1_copy"):
        assert np.isfinite(saved["goal"][key]), key
    for name in ("imagined_goal", "no_goal", "true_goal"):
        assert 0.0 <= saved["action_token_accuracy"][name] <= 100.0
    assert saved["localization"]["n"] >= 1 and 0.0 <= saved["localization"]["IoU"] <= 100.0
    for name in ("FID", "CLIP similarity", "P-FID"):  # no weights given: no number, a reason
        m = saved["feature_metrics"][name]
        assert m["value"] is None and "no weights supplied" in m["reason"], m
    assert "| goal metric | imagined | copy initial |" in wm_exp.table(result)


def test_boxes_are_scored_in_the_runs_workspace(world_model_runs, world, episodes, monkeypatch):
    """A loop whose localisation step and goal span give back the true boxes scores IoU 100: the
    truth is read in the run's own workspace, as the loop decodes its boxes (it was read in the
    default 1 m box, which scored every box of a sim run 0)."""
    bounds, default = world.box_bounds, tk.DEFAULT_BOX_BOUNDS
    assert not np.allclose((*bounds.lo, *bounds.hi), (*default.lo, *default.hi))
    lo, hi = np.asarray(bounds.lo), np.asarray(bounds.hi)
    box = np.concatenate([lo + 0.2 * (hi - lo), lo + 0.5 * (hi - lo)])  # not a flat box
    text = ground("open <obj> the drawer </obj>", [box], bounds)
    episodes = [dict(ep, instruction=text) for ep in episodes]
    real = world.run_loop

    def run_loop(scene, instructions, seed=0):
        out = real(scene, instructions, seed=seed)
        out["boxes"] = [[o.box for o in tk.parse_objects(t, bounds).unwrap()] for t in instructions]
        out["image_text"] = list(instructions)  # the goal span repeats the grounded instruction
        return out

    monkeypatch.setattr(world, "run_loop", run_loop)
    args = ["--checkpoint", str(world_model_runs / "align"), "--batch-size", "2", *LOOP_ARGS]
    result = wm_exp.evaluate(world, tyro.cli(wm_exp.WorldModelRun, args=args), episodes)
    assert result["localization"]["n"] == result["goal_span_boxes"]["n"] == len(episodes)
    assert result["localization"]["IoU"] == pytest.approx(100.0)
    assert result["goal_span_boxes"]["IoU"] == pytest.approx(100.0)


def test_feature_metrics_with_supplied_weights(world_model_runs, world, episodes, tmp_path):
    """With weights files given, FID, CLIP similarity and P-FID are computed over the scored
    episodes, for the imagined goal and the copied initial state; the flags parse."""
    paths = write_tiny_feature_weights(tmp_path)
    args = ["--checkpoint", str(world_model_runs / "align"), "--batch-size", "2", *LOOP_ARGS,
            "--features.inception", str(paths["inception"]), "--features.clip",
            str(paths["clip"]), "--features.pointnet", str(paths["pointnet"])]  # fmt: skip
    cfg = tyro.cli(wm_exp.WorldModelRun, args=args)
    tiny = tiny_feature_configs()
    cfg = dataclasses.replace(cfg, features=dataclasses.replace(
        cfg.features, inception_cfg=tiny["inception"], clip_cfg=tiny["clip"],
        pointnet_cfg=tiny["pointnet"],
    ))  # fmt: skip
    result = wm_exp.evaluate(world, cfg, episodes)
    for name in ("FID", "CLIP similarity", "P-FID"):
        m = result["feature_metrics"][name]
        assert np.isfinite(m["value"]) and np.isfinite(m["copy"]), m
        assert m["num_samples"] == [len(episodes), len(episodes)], m
    assert -1.0 <= result["feature_metrics"]["CLIP similarity"]["value"] <= 1.0
    assert "| FID |" in wm_exp.table(result)
    with pytest.raises(ValueError, match=r"--features.clip=.*no such weights file"):
        wm_exp.FeatureWeights(clip=str(tmp_path / "missing.safetensors"))


def test_feature_metrics_without_samples_give_the_reason(tmp_path):
    """Weights given but nothing to score (no episode with a goal image or cloud): no number."""
    path = tmp_path / "w.safetensors"
    path.write_bytes(b"")
    weights = wm_exp.FeatureWeights(inception=str(path), clip=str(path), pointnet=str(path))
    for name, m in wm_exp._feature_metrics(weights, {}).items():
        assert m["name"] == name and m["value"] is None and m["reason"].startswith("no scored")


def test_experiment_interrupted_writes_the_batches_done(world_model_runs, world, tmp_path,
                                                        monkeypatch):  # fmt: skip
    """Ctrl-C in the first of two batches: that batch finishes, its episodes are written with
    `interrupted`, and the command exits with KeyboardInterrupt."""
    found = wm_exp.held_out_episodes
    monkeypatch.setattr(wm_exp, "held_out_episodes", lambda *a: found(*a) * 2)  # two batches
    real = world.run_loop

    def run_loop(*args, **kwargs):  # the first call gets a SIGINT while it runs
        monkeypatch.setattr(world, "run_loop", real)
        signal.raise_signal(signal.SIGINT)
        return real(*args, **kwargs)

    monkeypatch.setattr(world, "run_loop", run_loop)
    out = tmp_path / "wm"
    args = ["--checkpoint", str(world_model_runs / "align"), "--out", str(out), "--split",
            "train", "--max-episodes", "2", "--batch-size", "2", *LOOP_ARGS]  # fmt: skip
    with pytest.raises(KeyboardInterrupt, match="stopped after 2 of 4 episodes"):
        wm_exp.run(tyro.cli(wm_exp.WorldModelRun, args=args), world)
    saved = json.loads((out / "results.json").read_text())
    assert saved["episodes"] == 2 and saved["interrupted"] == {"done": 2, "requested": 4}
    assert np.isfinite(saved["goal"]["psnr"]) and (out / "goals.png").stat().st_size > 0
    assert wm_exp.table(saved).startswith("**Interrupted** after 2 of 4 episodes")


def test_exported_loop_equals_in_process(world, episodes, loop_out, tmp_path):
    from vla3d_jax.export.world_model import export_world_model

    manifest = export_world_model(world, tmp_path / "exported")
    assert set(manifest["steps"]) == {"localize", "imagine", "act", "act_goal"}
    assert manifest["platforms"] == ["cpu", "cuda", "tpu"]
    loaded = load_exported_world_model(tmp_path / "exported")
    scene, want = loop_out
    got = loaded.run_loop(scene, [e["instruction"] for e in episodes], seed=3)
    for key in ("rgb", "depth", "cloud", "image_ids", "pcd_ids", "ids", "actions", "ids_no_goal"):
        np.testing.assert_array_equal(np.asarray(got[key]), np.asarray(want[key]), err_msg=key)
    for a, b in zip(got["boxes"], want["boxes"], strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    bad = {k: v[:, :1] for k, v in scene.items()}  # one view instead of two
    with pytest.raises(ValueError, match="scene"):
        loaded.act(bad, ["open the drawer"] * len(episodes))


def test_every_step_lowers_for_tpu(world):
    specs = input_specs(world, 2)
    params = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), world.params)
    for name, fn in world.steps.items():
        assert_lowers(fn, params, *specs[name])


def test_a_text_run_refuses_prompts_longer_than_its_goal_models_read(world):
    # By default the loop's prompts are as long as the alignment run trained them.
    assert LOOP.max_prompt_tokens is None
    assert world.max_prompt_tokens == world.assets["config"]["loader"]["max_prompt_tokens"]
    with pytest.raises(ValueError, match="image_goal prompt is longer than the loop's max_prompt"):
        world.prompts("image_goal", i=["open the drawer " * 40])
    assets = world.assets | {"config": world.assets["config"] | {"condition": "text"}}
    limit = world.model.rgbd.text.cfg.max_len
    long = dataclasses.replace(LOOP, max_prompt_tokens=limit + 1)
    with pytest.raises(ValueError, match=f"max_prompt_tokens={limit + 1} is longer than the goal"):
        WorldModel(world.model, world.tokenizer, assets, long)


def test_goal_prompts_follow_the_goal_box_mode(world):
    text = "press <obj> the button </obj><loc1><loc1><loc1><loc9><loc9><loc9> to turn it on"
    box = np.array([0.0, 0.0, 0.1, 0.1, 0.1, 0.2], np.float32)
    decode = world.tokenizer.decode_batch
    stored = decode(world.goal_prompts([text])["image_goal"][0])[0]
    assert "<loc" not in stored and "<obj>" not in stored and "press the button" in stored
    mode = world.goal_boxes
    try:
        world.goal_boxes = "prompt"
        with pytest.raises(ValueError, match="needs boxes"):
            world.goal_prompts([text])
        grounded = decode(world.goal_prompts([text], [[box]])["pcd_goal"][0])[0]
    finally:
        world.goal_boxes = mode
    (obj,) = tk.parse_objects(grounded.split("Instruction: ")[1], world.box_bounds).unwrap()
    # The given box (quantised over the dataset's workspace, bins of at most 5.5 mm), not the
    # text's.
    assert world.box_bounds == SIM_WORKSPACE
    np.testing.assert_allclose(obj.box, box, atol=0.003)


def test_text_conditioned_imagine_traces(world):
    """The "text" ablation's loop: the goal prompts through the diffusion models' own text
    conditioners instead of the projector (traced abstractly)."""
    from vla3d_jax.infer import make_steps

    meta = {k: world.assets[k] for k in ("box_bounds", "action_bounds")}
    steps = make_steps(world.model, LOOP, meta | {"condition": "text"})
    params = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), world.params)
    out = jax.eval_shape(steps["imagine"], params, *input_specs(world, 2)["imagine"])
    assert out["rgb"].shape == (2, *world.image_size, 3)


def test_rollout_policy_wiring(world):
    b = 2
    h, w = world.image_size
    obs = {}
    for v in world.views:
        obs[f"rgb/{v}"] = jax.ShapeDtypeStruct((b, h, w, 3), np.uint8)
        obs[f"depth/{v}"] = jax.ShapeDtypeStruct((b, h, w), np.float32)
        obs[f"K/{v}"] = jax.ShapeDtypeStruct((b, 3, 3), np.float32)
        obs[f"cam2world/{v}"] = jax.ShapeDtypeStruct((b, 4, 4), np.float32)
    for imagine in (True, False):
        policy = world.as_rollout_policy(imagine)
        ids = policy.tokenize(["open the drawer", "turn on the led light"])
        assert ids.shape == (2, (3 if imagine else 1) * world.max_prompt_tokens)
        inp = PolicyInput(obs, ids, np.zeros(b, np.int32), np.ones(b, bool), np.ones(b, bool),
                          np.zeros(b, np.int32))  # fmt: skip
        params = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), world.params)
        keys = jax.random.split(jax.random.key(0), b)  # one per world, as the engine passes
        actions, _ = jax.eval_shape(policy.act, params, (), inp, keys)
        assert actions.shape == (b, 2, 7)


def test_closed_loop_runs_with_the_world_model_policy(world_model_runs, tmp_path, monkeypatch):
    """The imagined-goal world model as the policy of a real CALVIN-like rollout (not only
    traced, as above): the engine hands it one key per world. A Ctrl-C during the first of two
    chunks (sent when the progress bar first moves) stops the evaluation after it, with the
    report of that chunk written."""
    from experiments import evaluate

    class InterruptedBar(evaluate.tqdm):
        def update(self, n=1):
            super().update(n)
            signal.raise_signal(signal.SIGINT)

    monkeypatch.setattr(evaluate, "tqdm", InterruptedBar)
    out = tmp_path / "calvin"
    args = ["--suite", "calvin", "--policy", "world_model", "--chains", "4", "--chunk", "2",
            "--length", "1", "--steps", "20", "--strips", "0",
            "--checkpoint", str(world_model_runs / "align"), "--out", str(out),
            "--world-model.max-prompt-tokens", "128",  # the tiny corpus spells unseen tasks
            *[a.replace("--loop.", "--world-model.") for a in LOOP_ARGS]]  # fmt: skip
    with pytest.raises(KeyboardInterrupt, match="stopped after 2 of 4 chains"):
        evaluate.main(tyro.cli(evaluate.Evaluate, args=args))
    results = json.loads((out / "results.json").read_text())
    summary = results["summary"]
    assert summary["chains"] == 2 and summary["diverged"] == 0
    assert summary["interrupted"] == {"done": 2, "requested": 4}
    assert sum(t["attempts"] for t in summary["tasks"].values()) == 2
    assert results["card"]["policy"] == "world-model"
    assert len(json.loads((out / "episodes.json").read_text())) == 2
    assert "Interrupted** after 2 of 4 chains" in (out / "report.md").read_text()
