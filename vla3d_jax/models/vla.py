"""The full 3D-VLA backbone (paper §4.2): multi-view RGB-D scenes -> 3D encoder -> Q-Former ->
scene embeddings spliced after each `<scene>` token -> T5 encoder-decoder, with the token loss
and pure, jit-able generation (greedy or beam search, constrained per sample to free text, a box
or actions).

Batches are the input pipeline's dicts (`vla3d_jax.data.pipeline`; B batch, S scene slots, V
views, Lp prompt and La answer tokens); `VLAConfig.inputs_spec` lists the fields this model
reads and `VLAConfig.fake_batch` fills them with rendered box scenes and well-formed token ids.
"""

import functools
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from vla3d_jax.data.templates import FAMILIES
from vla3d_jax.models import decoding
from vla3d_jax.models.encoder3d import Backbone, Encoder3D, SceneTokens
from vla3d_jax.models.qformer import QFormer
from vla3d_jax.models.scene_recon import SceneRecon
from vla3d_jax.models.splice import Spliced, splice_scenes
from vla3d_jax.models.t5 import T5, shift_right
from vla3d_jax.models.vla_config import PROMPT_FIELDS, SCENE_FIELDS, Batch, VLAConfig, check_batch


def _split(rng: jax.Array | None, n: int) -> tuple[jax.Array | None, ...]:
    return (None,) * n if rng is None else tuple(jax.random.split(rng, n))


class VLA(nnx.Module):
    """Scene encoder, Q-Former and T5 (submodules `encoder`, `qformer`, `t5`), and the scene
    reconstruction head `recon` when `cfg.recon` is enabled (None otherwise).

    Every method takes an optional `rng`: given, it turns dropout on and randomises the first
    farthest-point pick of each scene (training); None is deterministic (evaluation).
    """

    def __init__(self, cfg: VLAConfig, *, rngs: nnx.Rngs, backbone: Backbone | None = None):
        self.cfg = cfg
        self.encoder = Encoder3D(cfg.encoder, rngs=rngs, backbone=backbone)
        self.qformer = QFormer(cfg.qformer, rngs=rngs)
        self.t5 = T5(cfg.t5, rngs=rngs)
        self.recon = (
            SceneRecon(cfg.recon, cfg.encoder, cfg.qformer.out_width, rngs=rngs, dtype=cfg.dtype)
            if cfg.recon.enabled
            else None
        )

    def scene_embeddings(self, batch: Batch, rng: jax.Array | None = None) -> jax.Array:
        """The B*S scenes through encoder and Q-Former -> [B, S, Q, D]; slots whose
        `scene_valid` is False are zeros (they are masked out of the sequence as well)."""
        return self.scene_pass(batch, rng)[1]

    def scene_pass(
        self, batch: Batch, rng: jax.Array | None = None
    ) -> tuple[SceneTokens, jax.Array]:
        """`scene_embeddings` with the encoder's tokens of the B*S scenes beside it (flattened
        to B*S, slot-major within a sample)."""
        check_batch(self.cfg, batch, SCENE_FIELDS)
        k_enc, k_qf = _split(rng, 2)
        b, s = batch["rgb"].shape[:2]

        def flat(x):
            return x.reshape((b * s,) + x.shape[2:])

        scenes = self.encoder(
            flat(batch["rgb"]),
            flat(batch["depth"]),
            flat(batch["K"]),
            flat(batch["cam2world"]),
            rng=k_enc,
        )
        q = self.qformer(scenes.features, scenes.valid, rng=k_qf)  # [B*S, Q, D]
        q = q.reshape((b, s) + q.shape[1:])
        return scenes, jnp.where(batch["scene_valid"][:, :, None, None], q, 0).astype(q.dtype)

    def embed_inputs(
        self, batch: Batch, rng: jax.Array | None = None, scenes: jax.Array | None = None
    ) -> Spliced:
        """Prompt token embeddings with the scene embeddings spliced in -> `Spliced` with embeds
        [B, Lp + S*Q, D] and mask [B, Lp + S*Q] bool (see `check_batch` for the checks).
        `scenes` are `scene_embeddings(batch, rng)` computed already (then `rng` is unused)."""
        check_batch(self.cfg, batch, SCENE_FIELDS + PROMPT_FIELDS)
        ids, mask, valid = batch["prompt_ids"], batch["prompt_mask"], batch["scene_valid"]
        if scenes is None:
            scenes = self.scene_embeddings(batch, rng)
        return splice_scenes(
            self.t5.embed(ids), ids, mask, scenes, self.cfg.scene_token_id, scene_valid=valid
        )

    def encode(
        self, batch: Batch, rng: jax.Array | None = None, scenes: jax.Array | None = None
    ) -> tuple[jax.Array, jax.Array]:
        """-> T5 encoder output [B, Lp + S*Q, D] and its mask [B, Lp + S*Q] bool (`scenes`: as
        in `embed_inputs`)."""
        k_in, k_t5 = _split(rng, 2)
        spliced = self.embed_inputs(batch, k_in, scenes)
        rngs = None if k_t5 is None else nnx.Rngs(dropout=k_t5)
        return self.t5.encode(spliced.embeds, spliced.mask, rngs=rngs), spliced.mask

    def decode(
        self,
        answer_ids: jax.Array,
        enc_out: jax.Array,
        enc_mask: jax.Array,
        rng: jax.Array | None = None,
    ) -> jax.Array:
        """Teacher-forced logits [B, La, V] of answer_ids [B, La] (decoder input: the answers
        shifted right behind the start id) given `encode`'s output."""
        if jnp.ndim(answer_ids) != 2:
            raise ValueError(f"answer_ids must be [B, La], got shape {jnp.shape(answer_ids)}")
        dec_ids = shift_right(jnp.asarray(answer_ids), self.cfg.t5.decoder_start_id)
        rngs = None if rng is None else nnx.Rngs(dropout=rng)
        return self.t5.decode(dec_ids, enc_out, enc_mask, rngs=rngs)

    def __call__(
        self, batch: Batch, rng: jax.Array | None = None, scenes: jax.Array | None = None
    ) -> jax.Array:
        """Teacher-forced logits [B, La, V] of `batch["answer_ids"]`: `encode` then `decode`
        (`scenes`: as in `embed_inputs`)."""
        check_batch(self.cfg, batch, ("answer_ids",))
        k_enc, k_dec = _split(rng, 2)
        enc_out, enc_mask = self.encode(batch, k_enc, scenes)
        return self.decode(batch["answer_ids"], enc_out, enc_mask, k_dec)

    def scene_rng(self, rng: jax.Array | None) -> jax.Array | None:
        """The key `__call__(batch, rng)` hands `scene_embeddings`: precomputing the scenes with
        it gives the same forward pass as letting the call compute them."""
        k_enc = _split(rng, 2)[0]
        return _split(k_enc, 2)[0]


# ------------------------------------------------------------------------------------- loss


def token_metrics(
    logits: jax.Array, targets: jax.Array, mask: jax.Array, family: jax.Array
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Cross-entropy (float32) averaged over the answer tokens where `mask` is True, with token
    accuracy, the token count and, per task family, its mean loss (`loss_<family>`, a
    placeholder 0 when the batch has none: `metrics_log.without_empty` drops it) and token count
    (`tokens_<family>`, which `metrics_log.weighted_mean` weights averages over batches by).

    logits: [B, T, V], targets: [B, T] int, mask: [B, T] bool, family: [B] int.
    """
    logp = jax.nn.log_softmax(logits.astype(jnp.float32), axis=-1)
    nll = -jnp.take_along_axis(logp, targets[..., None], axis=-1)[..., 0]
    w = mask.astype(jnp.float32)
    count = w.sum()
    loss = (nll * w).sum() / jnp.maximum(count, 1.0)
    correct = (jnp.argmax(logits, axis=-1) == targets).astype(jnp.float32)
    metrics = {"accuracy": (correct * w).sum() / jnp.maximum(count, 1.0), "tokens": count}
    onehot = (family[:, None] == jnp.arange(len(FAMILIES))).astype(jnp.float32)  # [B, F]
    fam_nll = jnp.einsum("bt,bf->f", nll * w, onehot)
    fam_count = jnp.einsum("bt,bf->f", w, onehot)
    for f, name in enumerate(FAMILIES):
        metrics[f"loss_{name}"] = fam_nll[f] / jnp.maximum(fam_count[f], 1.0)
        metrics[f"tokens_{name}"] = fam_count[f]
    return loss, metrics


def loss_fn(model: VLA, batch: Batch, rng: jax.Array | None) -> tuple[jax.Array, dict]:
    """The train step's `loss_fn(model, batch, rng) -> (loss, metrics)`: answer-token
    cross-entropy with dropout and random sampling drawn from `rng`, plus `cfg.recon.weight`
    times the scene reconstruction loss when the model has that head (then the metrics add
    `token_loss` and the head's `recon_*`)."""
    tokens, scenes = model.scene_pass(batch, model.scene_rng(rng))
    logits = model(batch, rng, scenes)
    loss, metrics = token_metrics(
        logits, batch["answer_ids"], batch["answer_mask"], batch["family"]
    )
    if model.recon is None:
        return loss, metrics
    recon_loss, recon_metrics = model.recon.loss(scenes, tokens, batch["scene_valid"])
    metrics = metrics | recon_metrics | {"token_loss": loss}
    return loss + model.cfg.recon.weight * recon_loss, metrics


def eval_loss_fn(model: VLA, batch: Batch, rng: jax.Array | None = None) -> tuple[jax.Array, dict]:
    """`loss_fn` without dropout or random sampling (`rng` is ignored): for held-out batches."""
    del rng
    return loss_fn(model, batch, None)


# ------------------------------------------------------------------------------- generation


@functools.cache
def constraint(cfg: VLAConfig) -> decoding.Constraint:
    """The free / box / actions decoding machine of this config's vocabulary."""
    return decoding.build_constraint(cfg.token_ids(), cfg.t5.vocab_size, cfg.t5.eos_id)


def generate(
    graphdef: nnx.GraphDef,
    params: nnx.State | dict,
    batch: Batch,
    *,
    max_len: int = 50,
    num_beams: int = 1,
    length_penalty: float = 1.0,
    constrained: bool = True,
) -> decoding.Generated:
    """Answers for a batch: encode once, then greedy (`num_beams=1`) or beam search.

    Pure (jit with `graphdef`, `max_len`, `num_beams`, `length_penalty`, `constrained` static;
    or use `make_generate`). With `constrained`, each sample follows its `batch["mode"]` (free
    text, one box, or action units). Returns ids [B, max_len] (pad after eos), lengths, scores.
    """
    model = nnx.merge(graphdef, params)
    check_batch(model.cfg, batch, SCENE_FIELDS + PROMPT_FIELDS + (("mode",) if constrained else ()))
    enc_out, enc_mask = model.encode(batch)
    t5_graphdef, t5_params = nnx.split(model.t5)
    kw = {"max_len": max_len}
    if constrained:
        kw |= {"constraint": constraint(model.cfg), "modes": batch["mode"]}
    if num_beams == 1:
        return decoding.greedy(t5_graphdef, t5_params, enc_out, enc_mask, **kw)
    return decoding.beam_search(
        t5_graphdef, t5_params, enc_out, enc_mask, num_beams=num_beams,
        length_penalty=length_penalty, **kw,
    )  # fmt: skip


def make_generate(
    graphdef: nnx.GraphDef,
    *,
    max_len: int = 50,
    num_beams: int = 1,
    length_penalty: float = 1.0,
    constrained: bool = True,
) -> Callable[[nnx.State | dict, Batch], decoding.Generated]:
    """A jitted `fn(params, batch) -> decoding.Generated` (see `generate`)."""
    fn = functools.partial(
        generate, graphdef, max_len=max_len, num_beams=num_beams,
        length_penalty=length_penalty, constrained=constrained,
    )  # fmt: skip
    return jax.jit(fn)


def decode_answers(ids: decoding.Generated | jax.Array | np.ndarray, tokenizer: Any) -> list[str]:
    """Host-side: generated ids [B, L] (or a `Generated`) -> B texts, each up to its first eos,
    padding dropped, special tokens kept verbatim (parse them with `tokens.parse_box` etc.)."""
    if isinstance(ids, decoding.Generated):
        ids = ids.ids
    ids = np.asarray(ids)
    if ids.ndim != 2:
        raise ValueError(f"ids must be [B, L], got shape {ids.shape}")
    return tokenizer.decode_batch(ids)
