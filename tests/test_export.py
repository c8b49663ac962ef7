"""The policy step and its exported artifact: action decoding, export round trip (cpu, cuda and
tpu lowered into one artifact), the consumer example without vla3d_jax, and clear errors."""

import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest
from flax import nnx

from vla3d_jax import tokens as tk
from vla3d_jax.data.sim import SIM_ACTION_BOUNDS
from vla3d_jax.export import artifact
from vla3d_jax.export.policy import PolicyConfig, VLAPolicy, decode_units
from vla3d_jax.models.vla import VLAConfig
from vla3d_jax.tokenizer import TokenizerConfig

ROOT = Path(__file__).resolve().parents[1]
H, W, B = 24, 32, 2


@pytest.fixture(scope="module")
def policy():
    corpus = ["open the drawer", "push the red block", "turn on the light", "Predict key actions."]
    tok = TokenizerConfig(hard_vocab_limit=False).train(corpus * 30, None)
    vcfg = VLAConfig.debug(num_views=2, height=H, width=W).with_tokenizer(tok)
    graphdef, params = nnx.split(vcfg.create(nnx.Rngs(0)))
    cfg = PolicyConfig(max_units=2, max_prompt_tokens=48)
    return VLAPolicy(vcfg, graphdef, params, tok, ("front", "wrist"), SIM_ACTION_BOUNDS, cfg, {})


def _obs(seed=0):
    rng = np.random.default_rng(seed)
    obs = {}
    for v in ("front", "wrist"):
        obs[f"rgb/{v}"] = rng.integers(0, 256, (B, H, W, 3)).astype(np.uint8)
        obs[f"depth/{v}"] = rng.uniform(0.4, 1.5, (B, H, W)).astype(np.float32)
        k = np.array([[W, 0, W / 2], [0, W, H / 2], [0, 0, 1]], np.float32)
        obs[f"K/{v}"] = np.broadcast_to(k, (B, 3, 3)).copy()
        obs[f"cam2world/{v}"] = np.broadcast_to(np.eye(4, dtype=np.float32), (B, 4, 4)).copy()
    return obs


@pytest.fixture(scope="module")
def exported(policy, tmp_path_factory):
    out = tmp_path_factory.mktemp("export") / "artifact"
    return out, artifact.export_policy(policy, out)


def test_decode_units_reads_whole_units_and_holds_the_last(policy):
    vocab = policy.vcfg.token_ids()
    actions = np.array([[0.1, -0.2, 0.3, 3.0, 0.1, -0.5, 1.0], [0.2, 0.0, 0.1, 3.1, 0.0, 0.5, 0.0]])
    bins = np.asarray(tk.quantize_actions(actions, SIM_ACTION_BOUNDS)[0])
    unit = lambda b: [*vocab.aloc[b[:3]], *vocab.arot[b[3:6]], vocab.gripper[b[6]]]  # noqa: E731
    eos = policy.vcfg.t5.eos_id
    ids = np.array([unit(bins[0]) + [vocab.act_sep] + unit(bins[1]) + [eos] + [0] * 8,
                    unit(bins[0]) + [eos] + [0] * 16])  # fmt: skip
    got, valid = decode_units(ids, vocab, policy.vcfg.t5.vocab_size, SIM_ACTION_BOUNDS, 3)
    got, valid = np.asarray(got), np.asarray(valid)
    assert valid.tolist() == [[True, True, False], [True, False, False]]
    np.testing.assert_allclose(got[0, :2, :3], actions[:, :3], atol=0.005)
    np.testing.assert_array_equal(got[1, 1], got[1, 0])  # held, not zeros
    assert got[0, 0, 6] == 1.0 and got[0, 1, 6] == 0.0


def test_exported_equals_in_process(policy, exported):
    out, manifest = exported
    assert manifest["platforms"] == ["cpu", "cuda", "tpu"]
    obs = _obs()
    texts = ["open the drawer", "turn on the light"]
    ids, mask = policy.prompts(texts)
    want = jax.jit(policy.step_fn())(policy.params, obs, ids, mask)
    got = artifact.load_exported(out)(obs, texts)
    np.testing.assert_array_equal(np.asarray(got[0]), np.asarray(want[0]))
    np.testing.assert_array_equal(np.asarray(got[1]), np.asarray(want[1]))
    # The symbolic batch: one world works with the same artifact.
    one = artifact.load_exported(out)({k: v[:1] for k, v in obs.items()}, texts[:1])
    assert np.asarray(one[0]).shape == (1, 2, 7)


def test_consumer_example_runs_without_vla3d_jax(exported):
    out, _ = exported
    code = (
        "import sys, runpy; sys.argv = ['x', sys.argv[1], '--instruction', 'open the drawer'];"
        "runpy.run_path(sys.argv[0] if False else 'examples/run_exported_policy.py',"
        " run_name='__main__');"
        "assert not any(m.startswith('vla3d_jax') for m in sys.modules), 'imported vla3d_jax'"
    )
    res = subprocess.run(
        [sys.executable, "-c", code, str(out)], cwd=ROOT, capture_output=True, text=True,
        timeout=240, env={"JAX_PLATFORMS": "cpu", "PATH": "/usr/bin:/bin"},
    )  # fmt: skip
    assert res.returncode == 0, res.stderr[-2000:]
    assert "'open the drawer':" in res.stdout


def test_bad_inputs_and_altered_files_are_clear_errors(exported, tmp_path):
    out, manifest = exported
    fn = artifact.load_exported(out)
    obs = _obs()
    with pytest.raises(artifact.ArtifactError, match=r"input 'rgb/front': shape"):
        fn({**obs, "rgb/front": obs["rgb/front"][:, :10]}, ["a", "b"])
    with pytest.raises(artifact.ArtifactError, match=r"input 'depth/wrist' is missing"):
        fn({k: v for k, v in obs.items() if k != "depth/wrist"}, ["a", "b"])
    copy = tmp_path / "copy"
    copy.mkdir()
    for f in out.iterdir():
        (copy / f.name).write_bytes(f.read_bytes())
    params = copy / artifact.FILES["params"]
    params.write_bytes(params.read_bytes()[:-1] + b"\0")
    with pytest.raises(artifact.ArtifactError, match="sha256 differs"):
        artifact.load_exported(copy)
