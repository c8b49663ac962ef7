"""Generation from an encoder output: greedy and beam search as `lax.while_loop`s over the model's
KV-cached decode step, with optional per-sequence constrained decoding (free text / one box /
actions) from a small finite-state machine over token classes.

Pure functions of arrays: `greedy(graphdef, params, enc_out, enc_mask, max_len=...)` merges the
model inside, so it runs under a plain `jax.jit` with `graphdef` and `max_len` static (or use
`make_generate`). The model is anything with `cfg` (eos_id, pad_id, decoder_start_id),
`init_cache(enc_out, enc_mask, max_len)` and `decode_step(ids, t, cache)`, e.g. `t5.T5`.
Decoded ids turn back into values with `tokens.ids_to_box` / `tokens.ids_to_actions` on the rows
of `trim(out, eos_id)` (EOS and padding removed).
"""

import functools
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx, struct

from vla3d_jax.tokens import TokenIds

# Modes, one per batch element (`modes` [B] int32).
FREE, BOX, ACTIONS = 0, 1, 2
MODE_NAMES = ("free", "box", "actions")
# Token classes the state machine reads; every id not listed is OTHER.
OTHER, LOC, ALOC, AROT, GRIPPER, ACT_SEP, EOS = range(7)
_NUM_CLASSES = 7
_FREE_STATE, _DONE_STATE = 0, 1
# Decode steps between two tests of the stop rule (see `_decode_loop`).
CHECK_EVERY = 8


@struct.dataclass
class Constraint:
    """A finite-state machine over token classes, applied per sequence.

    State s allows the tokens whose class c has `allowed[s, c]` (so the [S, V] allowed-token mask
    is `allowed[:, token_class]`), then moves to `next_state[s, c]`. Two more rules: a state with
    `min_back[s] = k > 0` only allows tokens whose `<loc>` bin is >= that of the token k positions
    back (a box's max >= its min), and a token is allowed only if the sequence can still reach an
    accepting state in the positions left (`to_finish`), so constrained outputs are never cut off
    at `max_len`.
    """

    token_class: jax.Array  # [V] int32 class of each token id
    token_bin: jax.Array  # [V] int32 bin of each <locN> id, -1 elsewhere
    allowed: jax.Array  # [S, C] bool
    next_state: jax.Array  # [S, C] int32
    min_back: jax.Array  # [S] int32
    to_finish: jax.Array  # [S] int32 fewest tokens to an accepting state (EOS counted)
    start: jax.Array  # [M] int32 start state of each mode
    min_tokens: tuple[int, ...] = struct.field(pytree_node=False)  # to_finish[start] per mode

    @property
    def vocab_size(self) -> int:
        return self.token_class.shape[0]


def build_constraint(
    vocab: TokenIds, vocab_size: int, eos_id: int, num_action_units: int | None = None
) -> Constraint:
    """The free / box / actions machine for one tokenizer (ids from `tokens.token_ids`).

    - free: any token; EOS ends the sequence.
    - box: exactly six `<loc>` tokens with max >= min per axis, then EOS.
    - actions: units `<aloc>x3 <arot>x3 <gripper0|1>` joined by `<ACT_SEP>`; EOS only right after
      a complete unit. With `num_action_units=n`, exactly n units.
    """
    if num_action_units is not None and (
        not isinstance(num_action_units, int) or num_action_units < 1
    ):
        raise ValueError(f"num_action_units must be None or an int >= 1, got {num_action_units!r}")
    token_class = np.full(vocab_size, OTHER, np.int32)
    token_bin = np.full(vocab_size, -1, np.int32)
    groups = {
        LOC: vocab.loc,
        ALOC: vocab.aloc,
        AROT: vocab.arot,
        GRIPPER: vocab.gripper,
        ACT_SEP: [vocab.act_sep],
        EOS: [eos_id],
    }
    for name, ids in zip(
        ("loc", "aloc", "arot", "gripper", "act_sep", "eos_id"), groups.values(), strict=True
    ):
        ids = np.asarray(ids)
        if np.any((ids < 0) | (ids >= vocab_size)):
            raise ValueError(
                f"{name} ids {ids[(ids < 0) | (ids >= vocab_size)][:4].tolist()} are "
                f"outside the model vocabulary [0, {vocab_size})"
            )
    if eos_id in vocab.token_of:
        raise ValueError(f"eos_id={eos_id} is the id of {vocab.token_of[eos_id]!r}")
    for cls, ids in groups.items():
        token_class[np.asarray(ids)] = cls
    token_bin[vocab.loc] = np.arange(len(vocab.loc))

    allowed, nxt, back = [], [], []

    def state(trans: dict[int, int], min_back: int = 0) -> int:
        row = np.zeros(_NUM_CLASSES, bool)
        row[list(trans)] = True
        allowed.append(row)
        nxt.append([trans.get(c, len(nxt)) for c in range(_NUM_CLASSES)])
        back.append(min_back)
        return len(allowed) - 1

    every = range(_NUM_CLASSES)
    state({c: _DONE_STATE if c == EOS else _FREE_STATE for c in every})  # free
    state(dict.fromkeys(every, _DONE_STATE))  # done (sequences stop here)

    def chain(classes: list[int], then: dict[int, int], min_back: list[int]) -> tuple[int, int]:
        """States that emit `classes` in order and a last one with the transitions `then`
        (built backwards). Returns the first and the last state."""
        last = s = state(then)
        for cls, k in zip(reversed(classes), reversed(min_back), strict=True):
            s = state({cls: s}, k)
        return s, last

    box_start, _ = chain([LOC] * 6, {EOS: _DONE_STATE}, [0, 0, 0, 3, 3, 3])
    unit = [ALOC] * 3 + [AROT] * 3 + [GRIPPER]
    if num_action_units is None:
        # The "unit complete" state loops back to the unit's first state through ACT_SEP.
        act_start, complete = chain(unit, {EOS: _DONE_STATE, ACT_SEP: _DONE_STATE}, [0] * 7)
        nxt[complete][ACT_SEP] = act_start
    else:
        act_start = _DONE_STATE
        for i in range(num_action_units):  # backwards: the last unit is followed by EOS
            then = {ACT_SEP: act_start} if i else {EOS: _DONE_STATE}
            act_start, _ = chain(unit, then, [0] * 7)

    allowed, nxt = np.array(allowed), np.array(nxt, np.int32)
    to_finish = _distances(allowed, nxt)
    start = np.array([_FREE_STATE, box_start, act_start], np.int32)
    return Constraint(
        token_class,
        token_bin,
        allowed,
        nxt,
        np.array(back, np.int32),
        to_finish,
        start,
        tuple(int(d) for d in to_finish[start]),
    )


def _distances(allowed: np.ndarray, nxt: np.ndarray) -> np.ndarray:
    """Fewest tokens from each state to an accepting one (free, done); unreachable -> large."""
    big = np.iinfo(np.int32).max // 2
    dist = np.full(len(allowed), big, np.int64)
    dist[[_FREE_STATE, _DONE_STATE]] = 0
    for _ in range(len(allowed)):
        step = np.where(allowed, 1 + dist[nxt], big).min(axis=1)
        step[[_FREE_STATE, _DONE_STATE]] = 0
        dist = np.minimum(dist, step)
    return dist.astype(np.int32)


class Generated(NamedTuple):
    """Generated token ids (without the start token) with their lengths and scores."""

    ids: jax.Array  # [B, max_len] int32; pad after the EOS
    lengths: jax.Array  # [B] int32 tokens up to and including the EOS (max_len without one)
    scores: jax.Array  # [B] float32: sum of log-probs (greedy), length-normalised (beam search)


def trim(out: Generated, eos_id: int) -> list[np.ndarray]:
    """Host-side: each row's tokens before its EOS (all of them for a row that has none)."""
    ids, lengths = np.asarray(out.ids), np.asarray(out.lengths)
    rows = []
    for row, n in zip(ids, lengths, strict=True):
        rows.append(row[: n - 1] if n and row[n - 1] == eos_id else row[:n])
    return rows


def _check_inputs(model, max_len, constraint, modes, batch):
    """Validate static arguments; returns the constraint as jax arrays and modes [B] int32."""
    if not isinstance(max_len, int) or max_len < 1:
        raise ValueError(f"max_len must be a positive (static) int, got {max_len!r}")
    if constraint is None:
        if modes is not None:
            raise ValueError("modes were given without a constraint; pass build_constraint(...)")
        return None, None
    if constraint.vocab_size != model.cfg.vocab_size:
        raise ValueError(
            f"constraint covers {constraint.vocab_size} token ids, the model {model.cfg.vocab_size}"
        )
    for mode, need in enumerate(constraint.min_tokens):
        if need > max_len:
            raise ValueError(
                f"max_len={max_len} cannot hold a {MODE_NAMES[mode]!r} output, "
                f"which needs {need} tokens"
            )
    if modes is None:
        raise ValueError("a constraint needs modes [B] (FREE / BOX / ACTIONS per sequence)")
    if jnp.shape(modes) != (batch,):
        raise ValueError(f"modes must have shape [B={batch}], got {jnp.shape(modes)}")
    try:
        concrete = np.asarray(modes)
    except jax.errors.TracerArrayConversionError:  # under jit: out-of-range ids clamp
        concrete = None
    if concrete is not None and not np.all((concrete >= 0) & (concrete < len(MODE_NAMES))):
        raise ValueError(
            f"modes must be in [0, {len(MODE_NAMES)}) (free/box/actions), got {concrete}"
        )
    return jax.tree.map(jnp.asarray, constraint), jnp.asarray(modes, jnp.int32)


def _allowed(c: Constraint, state, history, t, max_len) -> jax.Array:
    """Allowed-token mask [N, V] for states [N], given tokens so far history [N, max_len]."""
    fits = c.to_finish[c.next_state[state]] <= max_len - t - 1  # [N, C]
    ok = jnp.take(c.allowed[state] & fits, c.token_class, axis=1)  # [N, V]
    back = c.min_back[state]
    prev = jnp.take_along_axis(history, jnp.clip(t - back, 0)[:, None], axis=1)[:, 0]
    prev_bin = c.token_bin[prev]
    return ok & ((back == 0)[:, None] | (c.token_bin[None, :] >= prev_bin[:, None]))


def _lengths(ids: jax.Array, eos_id: int) -> jax.Array:
    is_eos = ids == eos_id
    return jnp.where(is_eos.any(-1), jnp.argmax(is_eos, -1) + 1, ids.shape[-1]).astype(jnp.int32)


def _decode_loop(body, carry, *, max_len: int, check_every: int, done, cache_at: int):
    """Run `body` (one decode step, carry[0] the position t) until `done(carry)` is all True or
    `max_len` steps have run, testing the stop rule only every `check_every` steps.

    A `lax.while_loop` on a GPU copies its predicate to the host and waits for it on every
    iteration, which leaves the GPU idle while the next step's kernels are launched; a loop of
    known trip count runs without that. So the while loop here runs chunks of `check_every`
    steps, each a `fori_loop` of fixed length (a whole fixed-length answer can be one chunk).
    Steps past `max_len` leave the carry as it was, except the KV cache (`carry[cache_at]`),
    whose writes there are clamped to its last position and never read again.
    """
    if not isinstance(check_every, int) or check_every < 1:
        raise ValueError(f"check_every must be a positive int, got {check_every!r}")

    def step(_, carry):
        new = body(carry)
        live = carry[0] < max_len
        return tuple(
            n if i in (0, cache_at) else jax.tree.map(lambda a, b: jnp.where(live, a, b), n, o)
            for i, (n, o) in enumerate(zip(new, carry, strict=True))
        )

    def chunk(carry):
        return jax.lax.fori_loop(0, min(check_every, max_len), step, carry)

    def cond(carry):
        return (carry[0] < max_len) & ~jnp.all(done(carry))

    return jax.lax.while_loop(cond, chunk, carry)


def greedy(
    graphdef: nnx.GraphDef,
    params: nnx.State | dict,
    enc_out: jax.Array,
    enc_mask: jax.Array,
    *,
    max_len: int,
    constraint: Constraint | None = None,
    modes: jax.Array | None = None,
    check_every: int = CHECK_EVERY,
) -> Generated:
    """Greedy decoding. enc_out: [B, L, D], enc_mask: [B, L] bool; modes: [B] with a constraint.

    Stops when every sequence has emitted EOS (checked every `check_every` tokens) or after
    `max_len` tokens.
    """
    model = nnx.merge(graphdef, params)
    cfg, batch = model.cfg, enc_out.shape[0]
    constraint, modes = _check_inputs(model, max_len, constraint, modes, batch)
    cache = model.init_cache(enc_out, enc_mask, max_len)
    ids = jnp.full((batch, max_len), cfg.pad_id, jnp.int32)
    state = constraint.start[modes] if constraint is not None else jnp.zeros(batch, jnp.int32)
    start = jnp.full(batch, cfg.decoder_start_id, jnp.int32)
    zeros = jnp.zeros(batch, jnp.float32)
    carry = (jnp.int32(0), start, ids, cache, state, jnp.zeros(batch, bool), zeros)

    def body(carry):
        t, tok, ids, cache, state, done, score = carry
        logits, cache = model.decode_step(tok, t, cache)
        logp = jax.nn.log_softmax(logits.astype(jnp.float32), axis=-1)
        if constraint is not None:
            logp = jnp.where(_allowed(constraint, state, ids, t, max_len), logp, -jnp.inf)
        tok = jnp.argmax(logp, axis=-1).astype(jnp.int32)
        score = score + jnp.where(done, 0.0, jnp.take_along_axis(logp, tok[:, None], 1)[:, 0])
        tok = jnp.where(done, cfg.pad_id, tok)
        ids = jax.lax.dynamic_update_slice_in_dim(ids, tok[:, None], t, axis=1)
        if constraint is not None:
            state = constraint.next_state[state, constraint.token_class[tok]]
        return t + 1, tok, ids, cache, state, done | (tok == cfg.eos_id), score

    carry = _decode_loop(
        body, carry, max_len=max_len, check_every=check_every, done=lambda c: c[5], cache_at=3
    )
    _, _, ids, _, _, _, score = carry
    return Generated(ids, _lengths(ids, cfg.eos_id), score)


def beam_search(
    graphdef: nnx.GraphDef,
    params: nnx.State | dict,
    enc_out: jax.Array,
    enc_mask: jax.Array,
    *,
    max_len: int,
    num_beams: int = 3,
    length_penalty: float = 1.0,
    constraint: Constraint | None = None,
    modes: jax.Array | None = None,
    check_every: int = CHECK_EVERY,
) -> Generated:
    """Beam search as in Hugging Face `generate(num_beams=K)`; returns the best hypothesis.

    Each step keeps the top 2K continuations; an EOS among the top K finishes a hypothesis with
    score `sum_logprobs / length ** length_penalty` (length counts the EOS), the best K non-EOS
    ones keep running. A sequence stops once it has K finished hypotheses and its best candidate
    cannot beat the worst of them (HF's `early_stopping=False` rule); at `max_len` the running
    beams join the finished ones (the stop rule is checked every `check_every` tokens).
    enc_out: [B, L, D], enc_mask: [B, L]; modes: [B].
    """
    if not isinstance(num_beams, int) or num_beams < 1:
        raise ValueError(f"num_beams must be a positive int, got {num_beams!r}")
    model = nnx.merge(graphdef, params)
    cfg, batch, k = model.cfg, enc_out.shape[0], num_beams
    constraint, modes = _check_inputs(model, max_len, constraint, modes, batch)
    flat = batch * k
    cache = model.init_cache(
        jnp.repeat(enc_out, k, axis=0), jnp.repeat(enc_mask, k, axis=0), max_len
    )
    seqs = jnp.full((batch, k, max_len), cfg.pad_id, jnp.int32)
    run = jnp.where(jnp.arange(k) == 0, 0.0, -jnp.inf) * jnp.ones((batch, 1))  # only beam 0 lives
    state = jnp.zeros((batch, k), jnp.int32)
    if constraint is not None:
        state = jnp.broadcast_to(constraint.start[modes][:, None], (batch, k))
    fin_scores = jnp.full((batch, k), -jnp.inf)
    carry = (jnp.int32(0), seqs, run, state, cache, seqs, fin_scores, jnp.zeros(batch, bool))
    rows = jnp.arange(batch)[:, None]

    def norm(scores, length):
        return scores / length.astype(jnp.float32) ** length_penalty

    def body(carry):
        t, seqs, run, state, cache, fin_seqs, fin_scores, done = carry
        prev = jax.lax.dynamic_index_in_dim(seqs, jnp.maximum(t - 1, 0), axis=2, keepdims=False)
        tok = jnp.where(t == 0, cfg.decoder_start_id, prev).reshape(flat)
        logits, cache = model.decode_step(tok, t, cache)
        logp = jax.nn.log_softmax(logits.astype(jnp.float32), axis=-1)  # [B*K, V]
        if constraint is not None:
            mask = _allowed(
                constraint, state.reshape(flat), seqs.reshape(flat, max_len), t, max_len
            )
            logp = jnp.where(mask, logp, -jnp.inf)
        vocab = logp.shape[-1]
        cand = (run.reshape(flat, 1) + logp).reshape(batch, k * vocab)
        top, idx = jax.lax.top_k(cand, 2 * k)  # [B, 2K]
        parent, token = idx // vocab, (idx % vocab).astype(jnp.int32)
        grown = seqs[rows, parent].at[:, :, t].set(token)  # [B, 2K, max_len]

        is_eos = token == cfg.eos_id
        finish = is_eos & (jnp.arange(2 * k) < k) & jnp.isfinite(top) & ~done[:, None]
        new_fin = jnp.where(finish, norm(top, t + 1), -jnp.inf)
        all_scores = jnp.concatenate([fin_scores, new_fin], axis=1)
        fin_scores, pick = jax.lax.top_k(all_scores, k)
        fin_seqs = jnp.concatenate([fin_seqs, grown], axis=1)[rows, pick]

        run, pick = jax.lax.top_k(jnp.where(is_eos, -jnp.inf, top), k)
        seqs, parent, token = grown[rows, pick], parent[rows, pick], token[rows, pick]
        cache = cache.select((rows * k + parent).reshape(flat))
        if constraint is not None:
            state = constraint.next_state[state[rows, parent], constraint.token_class[token]]
        # HF's `early_stopping=False`: done when the best candidate, normalised by the current
        # length, cannot beat the worst of K finished hypotheses.
        full = jnp.isfinite(fin_scores[:, -1])
        done = done | (full & (norm(top[:, 0], t + 1) <= fin_scores[:, -1]))
        return t + 1, seqs, run, state, cache, fin_seqs, fin_scores, done

    carry = _decode_loop(
        body, carry, max_len=max_len, check_every=check_every, done=lambda c: c[-1], cache_at=4
    )
    t, seqs, run, _, _, fin_seqs, fin_scores, done = carry
    t = jnp.minimum(t, max_len)  # the loop counts whole chunks
    # Sequences still open at max_len: their running beams compete with the finished ones.
    open_scores = jnp.where(done[:, None], -jnp.inf, norm(run, t))
    scores = jnp.concatenate([fin_scores, open_scores], axis=1)
    best = jnp.argmax(scores, axis=1)
    ids = jnp.concatenate([fin_seqs, seqs], axis=1)[jnp.arange(batch), best]
    return Generated(ids, _lengths(ids, cfg.eos_id), scores[jnp.arange(batch), best])


def make_generate(
    graphdef: nnx.GraphDef,
    *,
    max_len: int,
    num_beams: int = 1,
    length_penalty: float = 1.0,
) -> Callable[..., Generated]:
    """A jitted `fn(params, enc_out, enc_mask, constraint=None, modes=None) -> Generated`:
    greedy for `num_beams=1`, else beam search."""
    if num_beams == 1:
        fn = functools.partial(greedy, graphdef, max_len=max_len)
    else:
        fn = functools.partial(
            beam_search,
            graphdef,
            max_len=max_len,
            num_beams=num_beams,
            length_penalty=length_penalty,
        )

    def generate(params, enc_out, enc_mask, constraint=None, modes=None):
        return fn(params, enc_out, enc_mask, constraint=constraint, modes=modes)

    return jax.jit(generate)
