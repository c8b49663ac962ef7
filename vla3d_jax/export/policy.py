"""The trained 3D-VLA model as a robot policy: observations + instruction -> 7-DoF actions.

    policy = from_checkpoint("runs/pretrain_small", PolicyConfig(mode="key"))
    fn = policy.step_fn()                          # pure: fn(params, obs, prompt_ids, prompt_mask)
    actions, valid = fn(policy.params, obs, ids, mask)      # [B, K, 7], [B, K]
    rollout_policy = policy.as_rollout_policy()    # for vla3d_jax.eval.rollout.Engine

A call encodes the current views as the prompt's one scene, `<scene></scene> INSTRUCTION.
Predict key actions.` (or dense), decodes under the actions constraint (whole
`<aloc>x3 <arot>x3 <gripper>` units) and de-quantises the units with the dataset's action bounds.
Up to K units come back; slots after the last decoded unit repeat it (so an executor idles there)
and are flagged invalid. Observation keys are the env's: `rgb/<view>` [B, H, W, 3] uint8,
`depth/<view>` [B, H, W], `K/<view>` [B, 3, 3], `cam2world/<view>` [B, 4, 4], in the views the
model was trained on.
"""

import dataclasses
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from vla3d_jax import tokens as tk
from vla3d_jax.data.pipeline import MODE_ACTIONS
from vla3d_jax.models import vla as vla_lib

UNIT = 8  # tokens per action unit: 3 <aloc>, 3 <arot>, <gripper>, then <ACT_SEP> or eos
PROMPTS = {
    "key": "<scene></scene>. {instruction}. Predict key actions.",
    "dense": "<scene></scene>. {instruction}. Predict dense actions.",
}


@dataclasses.dataclass(frozen=True)
class PolicyConfig:
    """How the model is run as a policy."""

    mode: str = "key"  # "key": keyframes (executed by interpolation) or "dense": one per step
    max_units: int = 10  # K: actions decoded per call
    num_beams: int = 1  # 1 = greedy
    max_prompt_tokens: int = 64  # instruction prompt length (longer prompts are an error)

    def __post_init__(self):
        if self.mode not in PROMPTS:
            raise ValueError(
                f"PolicyConfig.mode must be one of {tuple(PROMPTS)}, got {self.mode!r}"
            )
        if self.max_units < 1 or self.num_beams < 1:
            raise ValueError(f"PolicyConfig: max_units and num_beams must be >= 1, got {self}")


def _unit_table(vocab: tk.TokenIds, vocab_size: int) -> tuple[np.ndarray, np.ndarray]:
    """Per token id: its action bin (-1 if none) and its kind (0 other, 1 aloc, 2 arot, 3 grip)."""
    bins = np.full(vocab_size, -1, np.int32)
    kind = np.zeros(vocab_size, np.int32)
    bins[vocab.aloc], kind[vocab.aloc] = np.arange(tk.NUM_BINS), 1
    bins[vocab.arot], kind[vocab.arot] = np.arange(tk.NUM_BINS), 2
    bins[vocab.gripper], kind[vocab.gripper] = np.arange(2), 3
    return bins, kind


def decode_units(
    ids: jax.Array, vocab: tk.TokenIds, vocab_size: int, bounds: tk.ActionBounds, k: int
) -> tuple[jax.Array, jax.Array]:
    """Constrained action ids [B, >= K*8] -> actions [B, K, 7] and valid [B, K] (jit-able).

    A unit is valid when its 7 tokens are the expected kinds in order; invalid slots repeat the
    last valid unit (or are all zero with none: flagged invalid either way)."""
    bins_of, kind_of = (jnp.asarray(x) for x in _unit_table(vocab, vocab_size))
    units = ids[:, : k * UNIT].reshape(ids.shape[0], k, UNIT)[..., :7]
    kinds = kind_of[units]
    expect = jnp.asarray([1, 1, 1, 2, 2, 2, 3])
    valid = jnp.all(kinds == expect, axis=-1)
    valid = jnp.cumprod(valid, axis=-1).astype(bool)  # nothing after the first broken unit
    actions = tk.dequantize_actions(jnp.maximum(bins_of[units], 0), bounds)
    last = jnp.maximum(jnp.sum(valid, axis=-1) - 1, 0)  # [B]
    held = jnp.take_along_axis(actions, last[:, None, None], axis=1)  # [B, 1, 7]
    actions = jnp.where(valid[..., None], actions, held)
    return actions, valid


@dataclasses.dataclass
class VLAPolicy:
    """A loaded model with what a policy call needs (see the module docstring)."""

    vcfg: vla_lib.VLAConfig
    graphdef: nnx.GraphDef
    params: Any
    tokenizer: Any
    views: tuple[str, ...]
    action_bounds: tk.ActionBounds
    cfg: PolicyConfig
    assets: dict[str, Any]

    def prompts(self, instructions: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
        """Prompt ids [N, L] and mask for the instructions (host side)."""
        template = PROMPTS[self.cfg.mode]
        texts = [template.format(instruction=t.rstrip(". ")) for t in instructions]
        return self.tokenizer.encode_batch(texts, self.cfg.max_prompt_tokens)

    def batch(self, obs: dict[str, jax.Array], prompt_ids, prompt_mask) -> dict[str, jax.Array]:
        """The model batch of one scene per world built from env observations."""
        missing = [f"{k}/{v}" for v in self.views for k in ("rgb", "depth", "K", "cam2world")]
        missing = [m for m in missing if m not in obs]
        if missing:
            raise KeyError(f"policy observations lack {missing} (model views: {self.views})")
        s = self.vcfg.max_scenes

        def stack(key, empty):
            x = jnp.stack([obs[f"{key}/{v}"] for v in self.views], axis=1)  # [B, V, ...]
            pad = jnp.broadcast_to(jnp.asarray(empty, x.dtype), (x.shape[0], s - 1) + x.shape[1:])
            return jnp.concatenate([x[:, None], pad], axis=1)

        b = prompt_ids.shape[0]
        return {
            "rgb": stack("rgb", 0),
            "depth": stack("depth", jnp.inf).astype(jnp.float32),
            "K": stack("K", jnp.eye(3)).astype(jnp.float32),
            "cam2world": stack("cam2world", jnp.eye(4)).astype(jnp.float32),
            "scene_valid": jnp.arange(s)[None, :].repeat(b, 0) == 0,
            "prompt_ids": jnp.asarray(prompt_ids, jnp.int32),
            "prompt_mask": jnp.asarray(prompt_mask, bool),
            "mode": jnp.full((b,), MODE_ACTIONS, jnp.int32),
        }

    def step_fn(self):
        """The pure policy step `fn(params, obs, prompt_ids, prompt_mask) -> (actions, valid)`."""
        k, vcfg = self.cfg.max_units, self.vcfg
        vocab, bounds = vcfg.token_ids(), self.action_bounds

        def fn(params, obs, prompt_ids, prompt_mask):
            batch = self.batch(obs, prompt_ids, prompt_mask)
            out = vla_lib.generate(
                self.graphdef, params, batch, max_len=k * UNIT, num_beams=self.cfg.num_beams
            )
            return decode_units(out.ids, vocab, vcfg.t5.vocab_size, bounds, k)

        return fn

    def as_rollout_policy(self):
        """A `vla3d_jax.eval.rollout.Policy` (keyframe mode for "key", dense for "dense")."""
        from vla3d_jax.eval.rollout import Policy

        step = self.step_fn()
        pad = self.tokenizer.pad_id

        def tokenize(texts):
            return self.prompts(texts)[0]

        def init(params, inp, rng):
            del params, inp, rng
            return ()

        def act(params, state, inp, rng):
            del rng
            ids = inp.instruction
            actions, _ = step(params, inp.obs, ids, ids != pad)
            return actions, state

        return Policy(
            init=init,
            act=act,
            horizon=self.cfg.max_units,
            mode="keyframe" if self.cfg.mode == "key" else "dense",
            images=True,
            tokenize=tokenize,
            name=f"vla-{self.cfg.mode}",
        )


def from_checkpoint(workdir: str, cfg: PolicyConfig = PolicyConfig(), step: int | None = None):
    """The VLAPolicy of a pretraining checkpoint (parameters on the default device)."""
    from vla3d_jax.eval.offline import load_for_inference

    vcfg, tokenizer, graphdef, params, assets = load_for_inference(workdir, step)
    views = tuple(assets["dataset_features"]["views"])
    bounds = tk.ActionBounds(**assets["action_bounds"])
    return VLAPolicy(vcfg, graphdef, params, tokenizer, views, bounds, cfg, assets)
