"""`VLAConfig` (the 3D-VLA backbone's presets, token ids, input spec and fake batches) and
`check_batch`, which validates a batch against that spec. The model itself is `vla.VLA`."""

import dataclasses
import functools
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from vla3d_jax import tokens
from vla3d_jax.data.templates import FAMILIES
from vla3d_jax.models import decoding
from vla3d_jax.models.encoder3d import Backbone, Encoder3DConfig
from vla3d_jax.models.qformer import QFormerConfig
from vla3d_jax.models.scene_recon import SceneReconConfig
from vla3d_jax.models.splice import check_scene_tokens
from vla3d_jax.models.t5 import T5Config

if TYPE_CHECKING:
    from vla3d_jax.models.vla import VLA

Batch = Mapping[str, Any]
NUM_SPECIAL = len(tokens.special_tokens())
SCENE_OFFSET = tokens.special_tokens().index(tokens.SCENE_START)  # <scene> id - <loc0> id
SCENE_FIELDS = ("rgb", "depth", "K", "cam2world", "scene_valid")
PROMPT_FIELDS = ("prompt_ids", "prompt_mask")
ANSWER_FIELDS = ("answer_ids", "answer_mask", "family", "mode", "has_box", "target_box")


@dataclasses.dataclass(frozen=True)
class VLAConfig:
    """The three parts and how they meet. `mode` and `dtype` are set on every part here (they
    replace the parts' own `mode` / `dtype`); parameters stay float32."""

    encoder: Encoder3DConfig  # scene encoder; its feature_dim is the Q-Former's encoder_width
    qformer: QFormerConfig  # its out_width is the LLM width t5.d_model
    t5: T5Config  # vocabulary, pad / eos / start ids come from the tokenizer (`with_tokenizer`)
    # Id of `<loc0>`: the 779 interaction tokens are contiguous from it in `special_tokens()`
    # order, as `vla3d_jax.tokenizer.Tokenizer` guarantees (its `first_special_id`).
    first_special_id: int
    max_scenes: int = 2  # S scene slots per sample (initial and current / final)
    mode: str = "3d"  # "3d": lifted points with 3D positions; "2d": the paper's 2D baseline
    dtype: str = "float32"  # compute dtype of every part ("bfloat16" on accelerators)
    # Auxiliary scene reconstruction from the scene embeddings (`scene_recon`); weight 0: none.
    recon: SceneReconConfig = SceneReconConfig()

    def __post_init__(self):
        if self.mode not in ("3d", "2d"):
            raise ValueError(f"VLAConfig.mode must be '3d' or '2d', got {self.mode!r}")
        try:
            dtype = jnp.dtype(self.dtype)
        except TypeError as err:
            raise ValueError(f"VLAConfig.dtype={self.dtype!r} is not a dtype") from err
        if not jnp.issubdtype(dtype, jnp.floating):
            raise ValueError(f"VLAConfig.dtype must be a float dtype, got {dtype}")
        object.__setattr__(self, "dtype", dtype.name)
        if not isinstance(self.max_scenes, int) or self.max_scenes < 1:
            raise ValueError(f"VLAConfig.max_scenes must be an int >= 1, got {self.max_scenes!r}")
        enc, qf, t5 = self.encoder, self.qformer, self.t5
        if enc.feature_dim != qf.encoder_width:
            raise ValueError(
                f"VLAConfig: encoder.feature_dim={enc.feature_dim} must equal "
                f"qformer.encoder_width={qf.encoder_width} (the Q-Former reads the point features)"
            )
        if qf.out_width != t5.d_model:
            raise ValueError(
                f"VLAConfig: qformer.out_width={qf.out_width} must equal t5.d_model={t5.d_model} "
                "(scene embeddings are spliced into the LLM's input sequence)"
            )
        first, last = self.first_special_id, self.first_special_id + NUM_SPECIAL
        if not isinstance(first, int) or first < 0 or last > t5.vocab_size:
            raise ValueError(
                f"VLAConfig.first_special_id={first!r}: the {NUM_SPECIAL} interaction tokens "
                f"[first, first + {NUM_SPECIAL}) must lie inside t5.vocab_size={t5.vocab_size}"
            )
        for name in ("pad_id", "eos_id", "decoder_start_id"):
            if first <= getattr(t5, name) < last:
                raise ValueError(
                    f"VLAConfig: t5.{name}={getattr(t5, name)} falls among the interaction "
                    f"tokens [{first}, {last})"
                )
        if enc.mode != self.mode or enc.dtype != self.dtype:
            object.__setattr__(
                self, "encoder", dataclasses.replace(enc, mode=self.mode, dtype=self.dtype)
            )
        if qf.dtype != self.dtype:
            object.__setattr__(self, "qformer", dataclasses.replace(qf, dtype=self.dtype))
        if t5.dtype != self.dtype:
            object.__setattr__(self, "t5", dataclasses.replace(t5, dtype=self.dtype))

    # ------------------------------------------------------------------------------- presets

    @classmethod
    def debug(
        cls,
        vocab_size: int = 1100,
        first_special_id: int | None = None,
        *,
        num_views: int = 1,
        height: int = 32,
        width: int = 32,
        **overrides: Any,
    ) -> "VLAConfig":
        """A tiny model whose tests compile and run in CPU seconds (64 points, 4 queries, T5 of
        width 32 with 2 + 2 layers). Special tokens default to the last ids of the vocabulary,
        the layout `train_tokenizer` produces."""
        encoder = Encoder3DConfig(
            num_views=num_views, height=height, width=width, num_points=64, feature_dim=32,
            cnn_widths=(8, 16), cnn_strides=(2, 2), lift_stride=2,
        )  # fmt: skip
        qformer = QFormerConfig(
            num_queries=4, width=32, depth=2, num_heads=4, mlp_dim=64, encoder_width=32,
            out_width=32,
        )  # fmt: skip
        return cls._preset(
            encoder,
            qformer,
            dataclasses.replace(T5Config.debug(vocab_size), one_hot_embed=True),
            first_special_id,
            overrides,
        )

    @classmethod
    def small(
        cls,
        vocab_size: int = 1200,
        first_special_id: int | None = None,
        *,
        num_views: int = 2,
        height: int = 128,
        width: int = 128,
        **overrides: Any,
    ) -> "VLAConfig":
        """About 60M parameters, sized to learn on one GPU in ~15 minutes: 1024 points of width
        256, a 3-block Q-Former of width 256 with 32 queries, and a T5 of width 512 with 6 + 6
        layers. Pass the dataset's views and image size (the defaults are the simulator's)."""
        encoder = Encoder3DConfig(
            num_views=num_views, height=height, width=width, num_points=1024, feature_dim=256,
            cnn_widths=(32, 64, 128), cnn_strides=(2, 2, 2), lift_stride=4,
        )  # fmt: skip
        qformer = QFormerConfig(
            num_queries=32, width=256, depth=3, num_heads=4, mlp_dim=1024, encoder_width=256,
            out_width=512,
        )  # fmt: skip
        t5 = T5Config(
            vocab_size=vocab_size, d_model=512, d_kv=64, num_heads=8, d_ff=2048,
            num_encoder_layers=6, num_decoder_layers=6, one_hot_embed=True,
        )  # fmt: skip
        return cls._preset(encoder, qformer, t5, first_special_id, overrides)

    @classmethod
    def _preset(cls, encoder, qformer, t5, first_special_id, overrides) -> "VLAConfig":
        if first_special_id is None:
            first_special_id = t5.vocab_size - NUM_SPECIAL
        return cls(encoder, qformer, t5, first_special_id, **overrides)

    def with_encoder(self, **changes: Any) -> "VLAConfig":
        """This config with `Encoder3DConfig` fields replaced, e.g. the point sampler ("fps" or
        "voxel") or the workspace `bounds` of the dataset the model reads."""
        return dataclasses.replace(self, encoder=dataclasses.replace(self.encoder, **changes))

    def with_tokenizer(self, tokenizer: Any, vocab_multiple: int = 1) -> "VLAConfig":
        """This config with the vocabulary size, pad / eos / start ids and special-token ids of
        a `vla3d_jax.tokenizer.Tokenizer`; the embedding tables are rounded up to a multiple of
        `vocab_multiple` rows (ids past the tokenizer's are never produced by it)."""
        if not isinstance(vocab_multiple, int) or vocab_multiple < 1:
            raise ValueError(f"vocab_multiple must be an int >= 1, got {vocab_multiple!r}")
        vocab = -(-tokenizer.vocab_size // vocab_multiple) * vocab_multiple
        t5 = dataclasses.replace(
            self.t5,
            vocab_size=vocab,
            pad_id=tokenizer.pad_id,
            eos_id=tokenizer.eos_id,
            decoder_start_id=tokenizer.pad_id,
        )
        return dataclasses.replace(self, t5=t5, first_special_id=tokenizer.first_special_id)

    # --------------------------------------------------------------------------- derived ids

    @property
    def scene_token_id(self) -> int:
        """Id of `<scene>`: scene embeddings are spliced right after it."""
        return self.first_special_id + SCENE_OFFSET

    def token_ids(self) -> tokens.TokenIds:
        """Ids of every interaction token (for constrained decoding and id -> box / action)."""
        return _token_ids(self.first_special_id)

    def text_ids(self) -> np.ndarray:
        """Ids of ordinary text pieces: neither pad, eos, start nor an interaction token."""
        ids = np.arange(self.t5.vocab_size)
        special = (ids >= self.first_special_id) & (ids < self.first_special_id + NUM_SPECIAL)
        reserved = np.isin(ids, [self.t5.pad_id, self.t5.eos_id, self.t5.decoder_start_id])
        return ids[~special & ~reserved]

    @property
    def num_encoder_tokens(self) -> int:
        """Scene positions the splice adds to the prompt: S * Q."""
        return self.max_scenes * self.qformer.num_queries

    # ------------------------------------------------------------------------ model and data

    def create(self, rngs: nnx.Rngs, backbone: Backbone | None = None) -> "VLA":
        from vla3d_jax.models.vla import VLA  # the model module imports this one

        return VLA(self, rngs=rngs, backbone=backbone)

    def inputs_spec(
        self,
        batch: int,
        prompt_len: int,
        answer_len: int,
        views: int | None = None,
        height: int | None = None,
        width: int | None = None,
    ) -> dict[str, jax.ShapeDtypeStruct]:
        """Shapes and dtypes of the pipeline fields the model reads. Views and image size are the
        encoder's; passing others raises (the dataset and the model must agree)."""
        enc = self.encoder
        for name, given, want in (
            ("views", views, enc.num_views), ("height", height, enc.height),
            ("width", width, enc.width),
        ):  # fmt: skip
            if given is not None and given != want:
                raise ValueError(f"inputs_spec: {name}={given}, but the encoder takes {want}")
        for name, n in (("batch", batch), ("prompt_len", prompt_len), ("answer_len", answer_len)):
            symbolic = name == "batch" and not isinstance(n, int | float)  # jax.export dims
            if not symbolic and (not isinstance(n, int) or n < 1):
                raise ValueError(f"inputs_spec: {name} must be an int >= 1, got {n!r}")
        sv = (batch, self.max_scenes, enc.num_views)
        img = (enc.height, enc.width)
        f32, i32, b = jnp.float32, jnp.int32, jnp.bool_
        shapes = {
            "rgb": (sv + img + (3,), jnp.uint8),
            "depth": (sv + img, f32),
            "K": (sv + (3, 3), f32),
            "cam2world": (sv + (4, 4), f32),
            "scene_valid": ((batch, self.max_scenes), b),
            "prompt_ids": ((batch, prompt_len), i32),
            "prompt_mask": ((batch, prompt_len), b),
            "answer_ids": ((batch, answer_len), i32),
            "answer_mask": ((batch, answer_len), b),
            "family": ((batch,), i32),
            "mode": ((batch,), i32),
            "has_box": ((batch,), b),
            "target_box": ((batch, 6), f32),
        }
        return {k: jax.ShapeDtypeStruct(s, d) for k, (s, d) in shapes.items()}

    def fake_batch(
        self,
        rng: jax.Array,
        batch: int,
        prompt_len: int,
        answer_len: int,
        bounds: tokens.BoxBounds = tokens.DEFAULT_BOX_BOUNDS,
    ) -> dict[str, np.ndarray]:
        """`inputs_spec` filled like the pipeline fills it: 1..S rendered box scenes per sample
        (empty slots: black, depth inf, identity cameras), prompts of random text with one
        `<scene></scene>` per scene, and answers that follow each sample's family: free text, a
        box of six `<loc>` (min <= max), or whole action units. Host-side numpy."""
        from vla3d_jax.data.pipeline import FAMILY_MODES  # the pipeline owns family -> mode

        spec = self.inputs_spec(batch, prompt_len, answer_len)
        s, enc = self.max_scenes, self.encoder
        if prompt_len < 2 * s + 1 or answer_len < 8:
            raise ValueError(
                f"fake_batch needs prompt_len >= {2 * s + 1} (S scene pairs and eos) and "
                f"answer_len >= 8 (one action and eos), got {prompt_len}, {answer_len}"
            )
        seed = int(jax.random.randint(rng, (), 0, np.iinfo(np.int32).max))
        gen = np.random.default_rng(seed)
        views = enc.fake_inputs(batch * s, seed)
        views["K"] = views.pop("intrinsics")
        out = {k: np.array(v).reshape(spec[k].shape) for k, v in views.items()}
        out["scene_valid"] = np.arange(s) < gen.integers(1, s + 1, (batch, 1))
        empty = ~out["scene_valid"]
        out["rgb"][empty], out["depth"][empty] = 0, np.inf
        out["K"][empty], out["cam2world"][empty] = np.eye(3), np.eye(4)

        ids, text, t5 = self.token_ids(), self.text_ids(), self.t5
        out["prompt_ids"] = np.full((batch, prompt_len), t5.pad_id, np.int32)
        out["answer_ids"] = np.full((batch, answer_len), t5.pad_id, np.int32)
        out["family"] = gen.integers(0, len(FAMILIES), batch).astype(np.int32)
        out["mode"] = np.array([FAMILY_MODES.get(FAMILIES[f], 0) for f in out["family"]], np.int32)
        out["has_box"] = out["mode"] == decoding.BOX
        out["target_box"] = np.zeros((batch, 6), np.float32)
        for i in range(batch):
            prompt = list(gen.choice(text, gen.integers(0, prompt_len - 2 * s)))
            cuts = gen.integers(0, len(prompt) + 1, int(out["scene_valid"][i].sum()))
            for at in sorted(cuts, reverse=True):  # back to front: pairs never nest
                prompt[at:at] = [self.scene_token_id, self.scene_token_id + 1]
            prompt.append(t5.eos_id)
            out["prompt_ids"][i, : len(prompt)] = prompt
            if out["mode"][i] == decoding.BOX:
                lo, hi = np.sort(gen.integers(0, tokens.NUM_BINS, (2, 3)), axis=0)
                bins = np.concatenate([lo, hi])
                answer = list(ids.loc[bins])
                out["target_box"][i] = np.asarray(tokens.dequantize_boxes(bins, bounds))
            elif out["mode"][i] == decoding.ACTIONS:
                answer = []
                for u in range(int(gen.integers(1, answer_len // 8 + 1))):
                    b = gen.integers(0, tokens.NUM_BINS, 6)
                    grip = ids.gripper[gen.integers(0, 2)]
                    answer += [ids.act_sep] * (u > 0) + [*ids.aloc[b[:3]], *ids.arot[b[3:]], grip]
            else:
                answer = list(gen.choice(text, gen.integers(1, answer_len)))
            answer.append(t5.eos_id)
            out["answer_ids"][i, : len(answer)] = answer
        out["prompt_mask"] = out["prompt_ids"] != t5.pad_id
        out["answer_mask"] = out["answer_ids"] != t5.pad_id
        return {k: out[k].astype(spec[k].dtype) for k in spec}


@functools.cache
def _token_ids(first_special_id: int) -> tokens.TokenIds:
    return tokens.token_ids(
        {t: first_special_id + i for i, t in enumerate(tokens.special_tokens())}
    )


def check_batch(cfg: VLAConfig, batch: Batch, fields: tuple[str, ...] | None = None) -> None:
    """Raise a ValueError naming the field unless `batch` has `fields` (default: scenes and
    prompt; with answers if `answer_ids` is present) with the shapes and dtypes of
    `cfg.inputs_spec`. On concrete arrays it also checks that every sample has one `<scene>`
    token per valid scene (valid slots first); on tracers (under jit) shapes only, so check
    batches eagerly where they are made."""
    if fields is None:
        fields = SCENE_FIELDS + PROMPT_FIELDS + (ANSWER_FIELDS if "answer_ids" in batch else ())
    missing = [f for f in fields if f not in batch]
    if missing:
        raise ValueError(f"batch lacks field(s) {missing}; it has {sorted(batch)}")
    for name in ("prompt_ids", "answer_ids"):
        if name in fields and jnp.ndim(batch[name]) != 2:
            raise ValueError(f"batch[{name!r}] must be [B, L], got shape {jnp.shape(batch[name])}")
    if jnp.ndim(batch[fields[0]]) == 0:
        raise ValueError(f"batch[{fields[0]!r}] must have a leading batch axis, got a scalar")
    b = jnp.shape(batch[fields[0]])[0]
    lp = jnp.shape(batch["prompt_ids"])[1] if "prompt_ids" in fields else 1
    la = jnp.shape(batch["answer_ids"])[1] if "answer_ids" in fields else 1
    spec = cfg.inputs_spec(b, lp, la)
    for name in fields:
        x, want = batch[name], spec[name]
        if jnp.shape(x) != want.shape or jnp.result_type(x) != want.dtype:
            raise ValueError(
                f"batch[{name!r}] must be {want.dtype} {want.shape}, got "
                f"{jnp.result_type(x)} {jnp.shape(x)}"
            )
    if {"prompt_ids", "prompt_mask", "scene_valid"} <= set(fields):
        ids, mask, valid = (batch[k] for k in ("prompt_ids", "prompt_mask", "scene_valid"))
        if _is_local_value(ids, mask, valid):
            check_scene_tokens(ids, mask, cfg.scene_token_id, valid)


def _is_local_value(*xs: Any) -> bool:
    """True when every array is concrete and held whole by this process (not a tracer)."""
    return not any(
        isinstance(x, jax.core.Tracer) or (isinstance(x, jax.Array) and not x.is_fully_addressable)
        for x in xs
    )
