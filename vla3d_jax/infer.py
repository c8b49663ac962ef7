"""The 3D-VLA world-model loop from an alignment checkpoint: localise, imagine the goal, then act.

    wm = WorldModel.from_checkpoint("runs/align_small")
    out = wm.run_loop(scene, ["pull the handle to open <obj> the drawer </obj>"], seed=0)
    out["boxes"], out["goal_rgb"], out["goal_cloud"], out["actions"], out["actions_no_goal"]

A `scene` is one observation of B worlds in the model's views: rgb [B, V, H, W, 3] uint8, depth
[B, V, H, W] metres (inf: no return), K [B, V, 3, 3], cam2world [B, V, 4, 4]. Instructions may
mark their objects as `<obj> noun </obj>` (boxes after them are ignored and replaced).

1. `localize(scene, nouns)` -> one box per row: the localisation prompt, decoding constrained to
   six `<loc>` tokens (max >= min per axis).
2. `imagine(scene, instructions, seed, boxes=None)` -> the goal: the LLM writes the `<image>` and
   the `<pcd>` goal spans (free decoding), its decoder states over each span go through the
   projector (or, for a "text"-conditioned run, the prompts through the diffusion models' text
   conditioners) into the RGB-D and point diffusion samplers. With a run trained on `goal_boxes
   = "prompt"`, `boxes` (e.g. step 1's) are written into the goal prompts' instruction.
3. `act(scene, instructions, goal=None)` -> key actions (decoding constrained to whole action
   units): with a goal scene, the `goal_key_actions` prompt shows it as the second `<scene>`;
   without, the plain `key_actions` prompt. The imagined goal scene (`goal_scene`) is the
   generated RGB-D image in view 0 (the view the goal models generate) with the current
   cameras; the other views show nothing (depth inf), since no goal is imagined for them.

Each step is one jitted pure function of (params, arrays) (`localize_fn`, `imagine_fn`,
`act_fn`), which `export.world_model` serialises; prompts are tokenised on the host.
"""

import dataclasses
import re
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from vla3d_jax import tokens as tk
from vla3d_jax.data.pipeline import MODE_ACTIONS, MODE_BOX
from vla3d_jax.data.templates import BANK, SCENE
from vla3d_jax.export.policy import UNIT, decode_units
from vla3d_jax.models import decoding
from vla3d_jax.models import vla as vla_lib
from vla3d_jax.models.projector import IMAGE, PCD
from vla3d_jax.models.t5 import shift_right
from vla3d_jax.train import align_model

SCENE_FIELDS = ("rgb", "depth", "K", "cam2world")
# The prompts of the loop: paraphrase 0 of each template family.
PROMPTS = {
    "localization": BANK["localization"][0].format(s0=SCENE, o="{o}"),
    "image_goal": BANK["image_goal"][0].format(s0=SCENE, i="{i}"),
    "pcd_goal": BANK["pcd_goal"][0].format(s0=SCENE, i="{i}"),
    "key_actions": BANK["key_actions"][0].format(s0=SCENE, i="{i}"),
    "goal_key_actions": BANK["goal_key_actions"][0].format(s0=SCENE, s1=SCENE, i="{i}"),
}
_OBJ = re.compile(rf"{re.escape(tk.OBJ_START)}\s*(.*?)\s*{re.escape(tk.OBJ_END)}((?:<loc\d+>)*)")


@dataclasses.dataclass(frozen=True)
class WorldModelConfig:
    """Decoding and sampling of the loop."""

    goal_max_len: int = 48  # tokens a generated goal span answer may take (EOS included)
    action_units: int = 10  # K key-action units decoded per call
    # Prompt ids (longer prompts are an error); None: the alignment run's
    # LoaderConfig.max_prompt_tokens, the length its prompts were trained at.
    max_prompt_tokens: int | None = None
    rgbd_steps: int | None = None  # DDIM steps of the RGB-D goal (None: the model's default)
    point_steps: int | None = None  # DDIM steps of the point goal (None: the model's default)
    # Guidance: RGB-D (image, text) scales and the point model's text scale (None: defaults).
    rgbd_guidance: tuple[float, float] | None = None
    point_guidance: float | None = None

    def __post_init__(self):
        for field in ("goal_max_len", "action_units", "max_prompt_tokens"):
            value = getattr(self, field)
            if value is not None and value < 2:
                raise ValueError(f"WorldModelConfig.{field} must be >= 2, got {self}")
        for field in ("rgbd_steps", "point_steps"):
            value = getattr(self, field)
            if value is not None and value < 1:
                raise ValueError(f"WorldModelConfig.{field} must be >= 1 or None, got {value}")
        if self.rgbd_guidance is not None:
            object.__setattr__(self, "rgbd_guidance", tuple(map(float, self.rgbd_guidance)))


# ------------------------------------------------------------------------ instruction text


def split_instruction(text: str) -> tuple[str, list[str]]:
    """(plain instruction, the nouns of its `<obj> noun </obj>` spans in order); any boxes after
    the spans are dropped."""
    nouns = [m.group(1) for m in _OBJ.finditer(text)]
    plain = _OBJ.sub(lambda m: m.group(1), text)
    return re.sub(r"\s+", " ", plain).strip(), nouns


def ground(text: str, boxes: Sequence[np.ndarray | None], bounds: tk.BoxBounds) -> str:
    """`text` with its k-th object span followed by `boxes[k]` (as `<loc>` tokens; None: none),
    replacing the boxes it had."""
    spans = list(_OBJ.finditer(text))
    if len(spans) != len(boxes):
        raise ValueError(f"{len(boxes)} boxes for the {len(spans)} object spans of {text!r}")
    out, at = [], 0
    for m, box in zip(spans, boxes, strict=True):
        out.append(text[at : m.start()])
        out.append(tk.encode_object(m.group(1), box, bounds).text)
        at = m.end()
    return "".join(out) + text[at:]


# ------------------------------------------------------------------------------ the steps


def check_scene(
    views: int, image_size: tuple[int, int], scene: dict[str, Any], what: str = "scene"
) -> int:
    """Raise a ValueError naming the field unless `scene` holds one scene of `views` views of
    `image_size` (H, W); return the batch size."""
    v, (h, w) = views, image_size
    want = {"rgb": (v, h, w, 3), "depth": (v, h, w), "K": (v, 3, 3), "cam2world": (v, 4, 4)}
    b = None
    for name, tail in want.items():
        if name not in scene:
            raise ValueError(f"{what} lacks {name!r}; it needs {SCENE_FIELDS}")
        shape = tuple(np.shape(scene[name]))
        if shape[1:] != tail or (b is not None and shape[0] != b):
            raise ValueError(f"{what}[{name!r}] must be [B, *{tail}], got {shape}")
        b = shape[0]
    if np.dtype(scene["rgb"].dtype) != np.uint8:
        raise ValueError(f"{what}['rgb'] must be uint8, got {scene['rgb'].dtype}")
    return int(b)


def model_batch(
    vcfg: vla_lib.VLAConfig, scenes: Sequence[dict[str, Any]], prompt_ids, prompt_mask, mode: int
) -> dict[str, jax.Array]:
    """The model's batch showing `scenes` (each [B, V, ...]) in its first slots; the remaining
    slots are empty (black, depth inf, identity cameras) and masked."""
    s = vcfg.max_scenes
    if len(scenes) > s:
        raise ValueError(f"{len(scenes)} scenes for a model with max_scenes={s}")
    b = prompt_ids.shape[0]
    empty = {"rgb": 0, "depth": jnp.inf, "K": jnp.eye(3), "cam2world": jnp.eye(4)}
    out = {}
    for name, fill in empty.items():
        x = jnp.stack([jnp.asarray(sc[name]) for sc in scenes], axis=1)
        pad = jnp.broadcast_to(jnp.asarray(fill, x.dtype), (b, s - len(scenes)) + x.shape[2:])
        out[name] = jnp.concatenate([x, pad], axis=1)
    out["depth"] = out["depth"].astype(jnp.float32)
    out["K"], out["cam2world"] = out["K"].astype(jnp.float32), out["cam2world"].astype(jnp.float32)
    out["scene_valid"] = jnp.broadcast_to(jnp.arange(s) < len(scenes), (b, s))
    out["prompt_ids"] = jnp.asarray(prompt_ids, jnp.int32)
    out["prompt_mask"] = jnp.asarray(prompt_mask, bool)
    out["mode"] = jnp.full((b,), mode, jnp.int32)
    return out


def goal_scene(scene: dict[str, Any], rgb: jax.Array, depth: jax.Array) -> dict[str, jax.Array]:
    """The imagined goal as a scene: view 0 shows the generated rgb [B, H, W, 3] in [0, 1] and
    depth [B, H, W]; the other views show nothing. Cameras are the current scene's."""
    rgb8 = jnp.round(jnp.clip(rgb, 0.0, 1.0) * 255.0).astype(jnp.uint8)
    img = jnp.zeros_like(jnp.asarray(scene["rgb"])).at[:, 0].set(rgb8)
    dep = jnp.full(jnp.shape(scene["depth"]), jnp.inf, jnp.float32).at[:, 0].set(depth)
    return {"rgb": img, "depth": dep, "K": scene["K"], "cam2world": scene["cam2world"]}


def _box_of(ids: jax.Array, vocab: tk.TokenIds, vocab_size: int, bounds: tk.BoxBounds):
    """Constrained box ids [B, >= 6] -> boxes [B, 6] (jit-able)."""
    bins = np.full(vocab_size, 0, np.int32)
    bins[vocab.loc] = np.arange(tk.NUM_BINS)
    return tk.dequantize_boxes(jnp.asarray(bins)[ids[:, :6]], bounds)


def make_steps(model: align_model.AlignedVLA, cfg: WorldModelConfig, bounds: dict[str, Any]):
    """The pure steps of the loop over `params` (the model's `nnx.Param` state):

    - localize(params, scene, ids, mask) -> (boxes [B, 6], box ids [B, 8])
    - imagine(params, scene, image_ids, image_mask, pcd_ids, pcd_mask, seed) -> dict
    - act(params, scene, ids, mask) / act_goal(params, scene, goal, ids, mask) -> (ids [B, K*8],
      actions [B, K, 7], valid [B, K])
    """
    graphdef, _, rest = nnx.split(model, nnx.Param, ...)
    vcfg = model.cfg
    vocab, vocab_size = vcfg.token_ids(), vcfg.t5.vocab_size
    box_bounds = tk.BoxBounds(**bounds["box_bounds"])
    action_bounds = tk.ActionBounds(**bounds["action_bounds"])
    condition = bounds["condition"]
    k = cfg.action_units

    def merged(params):
        return nnx.merge(graphdef, params, rest)

    def localize(params, scene, ids, mask):
        m = merged(params)
        batch = model_batch(vcfg, [scene], ids, mask, MODE_BOX)
        # 6 <loc> + EOS; the constraint wants room for its longest minimum (one action unit).
        out = vla_lib.generate(*nnx.split(m), batch, max_len=UNIT)
        return _box_of(out.ids, vocab, vocab_size, box_bounds), out.ids

    def imagine(params, scene, image_ids, image_mask, pcd_ids, pcd_mask, seed):
        m = merged(params)
        b = image_ids.shape[0]
        both = {f: jnp.concatenate([scene[f], scene[f]]) for f in SCENE_FIELDS}
        batch = model_batch(
            vcfg, [both], jnp.concatenate([image_ids, pcd_ids]),
            jnp.concatenate([image_mask, pcd_mask]), decoding.FREE,
        )  # fmt: skip
        enc_out, enc_mask = m.encode(batch)
        t5_def, t5_params = nnx.split(m.t5)
        gen = decoding.greedy(t5_def, t5_params, enc_out, enc_mask, max_len=cfg.goal_max_len)
        ids = gen.ids
        dec_ids = shift_right(ids, vcfg.t5.decoder_start_id)
        hidden = m.t5.decode_hidden(dec_ids, enc_out, enc_mask)
        states = jnp.concatenate([hidden[:, 1:], jnp.zeros_like(hidden[:, :1])], axis=1)
        valid = (jnp.arange(ids.shape[1]) < gen.lengths[:, None]) & (ids != vcfg.t5.eos_id)
        conds, modality = align_model.goal_conditions(m, batch, ids, valid, states, condition)
        key = jax.random.key(seed)
        k_rgbd, k_point = jax.random.split(key)
        half = lambda x, i: x[i * b : (i + 1) * b]  # noqa: E731
        image_batch = jax.tree.map(lambda x: half(x, 0), batch)
        rgbd = m.rgbd.sample(
            image_batch, k_rgbd, *(half(c, 0) for c in conds["image"]),
            steps=cfg.rgbd_steps, guidance=cfg.rgbd_guidance,
        )  # fmt: skip
        point = m.point.sample(
            image_batch, k_point, *(half(c, 1) for c in conds["pcd"]),
            steps=cfg.point_steps, guidance=cfg.point_guidance,
        )  # fmt: skip
        return {
            "image_ids": half(ids, 0),
            "pcd_ids": half(ids, 1),
            "image_span_ok": half(modality, 0) == IMAGE,
            "pcd_span_ok": half(modality, 1) == PCD,
            "rgb": rgbd["rgb"],
            "depth": rgbd["depth"],
            "cloud": point["cloud"],
            "start_cloud": point["start_cloud"],
            "point_mask": point["point_mask"],
            "goal_scene": goal_scene(scene, rgbd["rgb"], rgbd["depth"]),
        }

    def _act(params, scenes, ids, mask):
        m = merged(params)
        batch = model_batch(vcfg, scenes, ids, mask, MODE_ACTIONS)
        out = vla_lib.generate(*nnx.split(m), batch, max_len=k * UNIT)
        actions, valid = decode_units(out.ids, vocab, vocab_size, action_bounds, k)
        return out.ids, actions, valid

    def act(params, scene, ids, mask):
        return _act(params, [scene], ids, mask)

    def act_goal(params, scene, goal, ids, mask):
        return _act(params, [scene, goal], ids, mask)

    return {"localize": localize, "imagine": imagine, "act": act, "act_goal": act_goal}


# ------------------------------------------------------------------------------ the model


class LoopHost:
    """The host side of the loop: prompts, checks and the order of the steps, over four step
    callables `self.call(name, *arrays)` ("localize", "imagine", "act", "act_goal")."""

    def __init__(
        self,
        tokenizer: Any,
        *,
        goal_boxes: str,
        box_bounds: tk.BoxBounds,
        views: tuple[str, ...],
        image_size: tuple[int, int],
        max_prompt_tokens: int,
    ):
        self.tokenizer, self.goal_boxes, self.box_bounds = tokenizer, goal_boxes, box_bounds
        self.views, self.image_size = tuple(views), tuple(image_size)
        self.max_prompt_tokens = max_prompt_tokens

    def call(self, name: str, *args: Any) -> Any:
        raise NotImplementedError

    def prompts(self, family: str, **fields: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
        """Token ids [N, max_prompt_tokens] and mask of the loop's `family` prompt, one per
        value of the (equally long) field lists (`o=` nouns or `i=` instructions)."""
        (name, values), *more = fields.items()
        if more:
            raise ValueError(f"prompts takes one field list, got {list(fields)}")
        if name == "o":
            values = [f"{tk.OBJ_START} {v.strip()} {tk.OBJ_END}" for v in values]
        texts = [PROMPTS[family].format(**{name: v.strip().rstrip(".")}) for v in values]
        try:
            return self.tokenizer.encode_batch(texts, self.max_prompt_tokens)
        except ValueError as err:
            raise ValueError(
                f"the {family} prompt is longer than the loop's max_prompt_tokens="
                f"{self.max_prompt_tokens} ({err}); raise WorldModelConfig.max_prompt_tokens "
                "(a 'text'-conditioned run cannot go past its goal models' text length)"
            ) from None

    def _scene(self, scene: dict[str, Any], rows: int | None = None, what: str = "scene"):
        b = check_scene(len(self.views), self.image_size, scene, what)
        if rows is not None and rows != b:
            raise ValueError(f"{rows} texts for a {what} batch of {b}")
        return {k: np.asarray(scene[k]) for k in SCENE_FIELDS}

    def localize(self, scene: dict[str, Any], nouns: Sequence[str]) -> np.ndarray:
        """One box [6] (metres, min then max corner) per row for the object `nouns[row]`."""
        sc = self._scene(scene, len(nouns))
        ids, mask = self.prompts("localization", o=list(nouns))
        boxes, _ = self.call("localize", sc, ids, mask)
        return np.asarray(boxes)

    def goal_prompts(
        self, instructions: Sequence[str], boxes: Sequence[Sequence[np.ndarray]] | None = None
    ) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """The `image_goal` and `pcd_goal` prompts. As in training, the instruction is plain
        text, except for a run aligned with `goal_boxes="prompt"`: then it keeps its object
        spans, each followed by its box (`boxes[row]`: one box per object span of the row)."""
        texts = []
        for row, text in enumerate(instructions):
            if self.goal_boxes == "prompt":
                if boxes is None:
                    raise ValueError(
                        "this run was aligned with goal_boxes='prompt': imagine needs boxes "
                        "(e.g. from localize) for the object spans of each instruction"
                    )
                texts.append(ground(text, boxes[row], self.box_bounds))
            else:
                texts.append(split_instruction(text)[0])
        return {f: self.prompts(f, i=texts) for f in ("image_goal", "pcd_goal")}

    def imagine(
        self,
        scene: dict[str, Any],
        instructions: Sequence[str],
        seed: int = 0,
        boxes: Sequence[Sequence[np.ndarray]] | None = None,
    ) -> dict[str, Any]:
        """The imagined goal of each row (see `make_steps`' imagine, plus "image_text" /
        "pcd_text": the generated goal spans as text)."""
        sc = self._scene(scene, len(instructions))
        p = self.goal_prompts(instructions, boxes)
        seed = np.asarray(seed, np.int32)
        out = self.call("imagine", sc, *p["image_goal"], *p["pcd_goal"], seed)
        out = jax.tree.map(np.asarray, out)
        out["image_text"] = self.tokenizer.decode_batch(out["image_ids"])
        out["pcd_text"] = self.tokenizer.decode_batch(out["pcd_ids"])
        return out

    def act(
        self,
        scene: dict[str, Any],
        instructions: Sequence[str],
        goal: dict[str, Any] | None = None,
    ) -> dict[str, np.ndarray]:
        """Key actions of each row: "ids" [B, K*8], "actions" [B, K, 7], "valid" [B, K]. With
        `goal` (a scene, e.g. `imagine(...)["goal_scene"]`) the goal-conditioned prompt."""
        sc = self._scene(scene, len(instructions))
        plain = [split_instruction(t)[0] for t in instructions]
        if goal is None:
            ids, mask = self.prompts("key_actions", i=plain)
            out = self.call("act", sc, ids, mask)
        else:
            g = self._scene(goal, len(instructions), "goal")
            ids, mask = self.prompts("goal_key_actions", i=plain)
            out = self.call("act_goal", sc, g, ids, mask)
        return dict(zip(("ids", "actions", "valid"), map(np.asarray, out), strict=True))

    def run_loop(
        self, scene: dict[str, Any], instructions: Sequence[str], seed: int = 0
    ) -> dict[str, Any]:
        """Localise every marked object, imagine the goal, act with and without it.

        Returns "boxes" (per row, one [6] box per object span), the `imagine` outputs (goal
        "rgb", "depth", "cloud", "goal_scene", the generated span texts ...), and `act`'s with
        the imagined goal ("ids", "actions", "valid") and without it ("*_no_goal")."""
        b = check_scene(len(self.views), self.image_size, scene)
        if len(instructions) != b:
            raise ValueError(f"{len(instructions)} instructions for a scene batch of {b}")
        pairs = [(row, n) for row, t in enumerate(instructions) for n in split_instruction(t)[1]]
        boxes: list[list[np.ndarray]] = [[] for _ in range(b)]
        if pairs:
            pad = -len(pairs) % b  # whole multiples of the batch: fewer distinct shapes
            rows = np.array([r for r, _ in pairs] + [0] * pad)
            nouns = [n for _, n in pairs] + ["object"] * pad
            found = self.localize({k: np.asarray(scene[k])[rows] for k in SCENE_FIELDS}, nouns)
            for i, (row, _) in enumerate(pairs):
                boxes[row].append(found[i])
        goal = self.imagine(scene, instructions, seed, boxes)
        with_goal = self.act(scene, instructions, goal["goal_scene"])
        without = self.act(scene, instructions)
        out = {"boxes": boxes, **goal, **with_goal}
        return out | {f"{k}_no_goal": v for k, v in without.items()}


class WorldModel(LoopHost):
    """An alignment checkpoint as the localise -> imagine -> act loop (see the module doc)."""

    def __init__(
        self,
        model: align_model.AlignedVLA,
        tokenizer: Any,
        assets: dict[str, Any],
        cfg: WorldModelConfig = WorldModelConfig(),
    ):
        run = assets["config"]
        if cfg.max_prompt_tokens is None:
            cfg = dataclasses.replace(cfg, max_prompt_tokens=run["loader"]["max_prompt_tokens"])
        enc = model.cfg.encoder
        super().__init__(
            tokenizer,
            goal_boxes=run["goal_boxes"],
            box_bounds=tk.BoxBounds(**assets["box_bounds"]),
            views=tuple(assets["dataset_features"]["views"]),
            image_size=(enc.height, enc.width),
            max_prompt_tokens=cfg.max_prompt_tokens,
        )
        self.model, self.assets, self.cfg, self.vcfg = model, assets, cfg, model.cfg
        self.condition = run["condition"]
        if self.condition == "text":  # the goal prompts go to the diffusion models' own text
            limit = min(model.rgbd.text.cfg.max_len, model.point.text.cfg.max_len)
            if cfg.max_prompt_tokens > limit:
                raise ValueError(
                    f"WorldModelConfig.max_prompt_tokens={cfg.max_prompt_tokens} is longer than "
                    f"the goal models' text conditioning ({limit} tokens), which a "
                    f"'text'-conditioned run feeds the goal prompts to; use at most {limit}"
                )
        self.action_bounds = tk.ActionBounds(**assets["action_bounds"])
        self.params = nnx.state(model, nnx.Param)
        meta = {k: assets[k] for k in ("box_bounds", "action_bounds")}
        self.steps = make_steps(model, cfg, meta | {"condition": self.condition})
        self.jitted = {name: jax.jit(fn) for name, fn in self.steps.items()}

    @classmethod
    def from_checkpoint(
        cls, workdir: str, cfg: WorldModelConfig = WorldModelConfig(), step: int | None = None
    ) -> "WorldModel":
        from vla3d_jax.train.align import model_from_checkpoint

        aligned = model_from_checkpoint(workdir, step)
        return cls(aligned.model, aligned.tokenizer, aligned.assets, cfg)

    def call(self, name: str, *args: Any) -> Any:
        return self.jitted[name](self.params, *args)

    def as_rollout_policy(self, imagine_goal: bool = True):
        """A `vla3d_jax.eval.rollout.Policy` (keyframe mode): at each call it imagines the goal
        from the current views and acts towards it (`imagine_goal=False`: the plain key-action
        prompt). Needs a run whose goal prompts hold no boxes (goal_boxes "stored" or "none")."""
        from vla3d_jax.eval.rollout import Policy

        if imagine_goal and self.goal_boxes == "prompt":
            raise ValueError(
                "a goal_boxes='prompt' run needs object spans with boxes in its goal prompts; "
                "environment instructions have none: use a 'stored' or 'none' run for rollouts"
            )
        length, pad, steps = self.max_prompt_tokens, self.tokenizer.pad_id, self.steps
        families = ("image_goal", "pcd_goal", "goal_key_actions") if imagine_goal else (
            "key_actions",)  # fmt: skip

        def tokenize(texts):
            plain = [split_instruction(t)[0] for t in texts]
            return np.concatenate([self.prompts(f, i=plain)[0] for f in families], axis=1)

        def scene_of(obs):
            missing = [
                f"{k}/{v}" for v in self.views for k in SCENE_FIELDS if f"{k}/{v}" not in obs
            ]
            if missing:
                raise KeyError(f"world-model observations lack {missing} (views {self.views})")
            out = {
                k: jnp.stack([obs[f"{k}/{v}"] for v in self.views], axis=1) for k in SCENE_FIELDS
            }
            return out | {"depth": out["depth"].astype(jnp.float32)}

        def init(params, inp, rng):
            del params, inp, rng
            return ()

        def act(params, state, inp, rng):
            ids = inp.instruction
            part = [ids[:, i * length : (i + 1) * length] for i in range(len(families))]
            scene = scene_of(inp.obs)
            if imagine_goal:
                # The engine passes one key per world; the goal samplers draw the batch's
                # noise from one seed, taken from the first world's key.
                seed = jax.random.randint(rng[0], (), 0, np.iinfo(np.int32).max)
                img, pcd, prompt = part
                goal = steps["imagine"](params, scene, img, img != pad, pcd, pcd != pad, seed)
                out = steps["act_goal"](params, scene, goal["goal_scene"], prompt, prompt != pad)
            else:
                out = steps["act"](params, scene, part[0], part[0] != pad)
            return out[1], state

        name = "world-model" + ("" if imagine_goal else "-no-goal")
        return Policy(init=init, act=act, horizon=self.cfg.action_units, mode="keyframe",
                      images=True, tokenize=tokenize, name=name)  # fmt: skip
