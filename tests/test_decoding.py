"""Generation: greedy and beam search against unrolled references, constrained decoding into
parseable boxes and actions, lowering, and a single trace per jitted generate."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from vla3d_jax import tokens
from vla3d_jax.models import decoding, t5
from vla3d_jax.testing import assert_lowers

CFG = t5.T5Config.debug()  # 1100 ids: pad, eos, unk, the 779 interaction tokens, then text
VOCAB = tokens.token_ids({tok: 3 + i for i, tok in enumerate(tokens.special_tokens())})
B, L = 3, 5


class BiasedT5(t5.T5):
    """T5 plus a fixed additive logit bias, to steer the random model in tests."""

    def __init__(self, cfg: t5.T5Config, *, rngs: nnx.Rngs):
        super().__init__(cfg, rngs=rngs)
        self.logit_bias = nnx.Param(jnp.zeros(cfg.vocab_size))

    def logits(self, hidden):
        return super().logits(hidden) + self.logit_bias[...]


@functools.cache
def setup(head_scale: float = 1.4, eos_bias: float = 0.0):
    """A random tiny model with a scaled head (logits of std ~1.4, so beams disagree), its
    encoder output and a jitted full teacher-forced decode (log-probs) for the references.
    Params are a pure dict."""
    graphdef, params = nnx.split(BiasedT5(CFG, rngs=nnx.Rngs(0)))
    params = nnx.to_pure_dict(params)
    params["lm_head"]["kernel"] *= head_scale
    params["logit_bias"] = params["logit_bias"].at[CFG.eos_id].set(eos_bias)
    b = CFG.fake_inputs(jax.random.key(1), B, L, 4)

    @jax.jit
    def encode(params, ids, mask):
        model = nnx.merge(graphdef, params)
        return model.encode(model.embed(ids), mask)

    @jax.jit
    def decode(params, dec_ids, enc, mask):
        return jax.nn.log_softmax(nnx.merge(graphdef, params).decode(dec_ids, enc, mask), -1)

    enc = encode(params, b["input_ids"], b["input_mask"])
    return graphdef, params, enc, b["input_mask"], functools.partial(decode, params)


def greedy_reference(decode, enc, mask, max_len):
    """Re-run the full decoder on the prefix and take the argmax: no cache involved. The prefix
    sits in a fixed-length buffer (later positions cannot affect it: the decoder is causal)."""
    ids = np.full((enc.shape[0], max_len + 1), CFG.pad_id, np.int32)
    ids[:, 0] = CFG.decoder_start_id
    done = np.zeros(enc.shape[0], bool)
    for t in range(max_len):
        nxt = np.asarray(jnp.argmax(decode(jnp.asarray(ids), enc, mask)[:, t], -1))
        nxt = np.where(done, CFG.pad_id, nxt)
        done |= nxt == CFG.eos_id
        ids[:, t + 1] = nxt
    return ids[:, 1:]


def beam_reference(decode, enc, mask, k, max_len):
    """Hugging Face's beam search written out with Python lists, one sequence at a time."""
    results = []
    for i in range(enc.shape[0]):
        beams, hyps, done = [([], 0.0)] + [([], -np.inf)] * (k - 1), [], False
        for t in range(max_len):
            ids = np.full((k, max_len + 1), CFG.pad_id, np.int32)  # fixed length, as above
            for row, (seq, _) in enumerate(beams):
                ids[row, : t + 1] = [CFG.decoder_start_id, *seq]
            e, m = jnp.repeat(enc[i : i + 1], k, 0), jnp.repeat(mask[i : i + 1], k, 0)
            logp = np.asarray(decode(jnp.asarray(ids), e, m)[:, t], np.float64)
            cand = np.array([score for _, score in beams])[:, None] + logp
            order = np.argsort(-cand.ravel(), kind="stable")[: 2 * k]
            running = []
            for rank, flat in enumerate(order):
                beam, tok = divmod(int(flat), logp.shape[1])
                seq, score = beams[beam][0] + [tok], cand.ravel()[flat]
                if tok == CFG.eos_id:
                    if rank < k:
                        hyps.append((score / (t + 1), seq))
                else:
                    running.append((seq, score))
                if len(running) == k:
                    break
            hyps = sorted(hyps, key=lambda h: -h[0])[:k]
            best_now = cand.ravel()[order[0]] / (t + 1)
            if len(hyps) == k and hyps[-1][0] >= best_now:
                done = True
                break
            beams = running
        if not done:
            hyps += [(score / max_len, seq) for seq, score in beams]
        score, seq = max(hyps, key=lambda h: h[0])
        results.append((seq + [CFG.pad_id] * (max_len - len(seq)), score))
    return np.array([r[0] for r in results]), np.array([r[1] for r in results])


# Shared jitted programs (tests reuse a few shapes so that compiles are few).
GREEDY = jax.jit(decoding.greedy, static_argnums=0, static_argnames="max_len")
BEAM = jax.jit(decoding.beam_search, static_argnums=0, static_argnames=("max_len", "num_beams"))
MAX_LEN = 8  # unconstrained tests
C_LEN, C_ROWS = 20, 8  # constrained tests: max_len and batch of random encoder outputs


def test_greedy_equals_the_unrolled_argmax():
    graphdef, params, enc, mask, decode = setup(eos_bias=4.0)
    out = GREEDY(graphdef, params, enc, mask, max_len=MAX_LEN)
    ref = greedy_reference(decode, enc, mask, MAX_LEN)
    np.testing.assert_array_equal(out.ids, ref)
    is_eos = ref == CFG.eos_id
    assert is_eos.any(), "pick a setting where some sequence stops early"
    expected = np.where(is_eos.any(1), is_eos.argmax(1) + 1, MAX_LEN)
    np.testing.assert_array_equal(out.lengths, expected)
    # Scores are the summed log-probabilities of the chosen tokens.
    full = decode(jnp.concatenate([jnp.zeros((B, 1), jnp.int32), out.ids[:, :-1]], 1), enc, mask)
    picked = jnp.take_along_axis(full, out.ids[..., None], -1)[..., 0]
    kept = jnp.arange(MAX_LEN) < out.lengths[:, None]
    np.testing.assert_allclose(out.scores, jnp.where(kept, picked, 0).sum(1), rtol=1e-4)


def test_beam_search_with_one_beam_is_greedy():
    graphdef, params, enc, mask, _ = setup(eos_bias=4.0)
    greedy = GREEDY(graphdef, params, enc, mask, max_len=MAX_LEN)
    beam = BEAM(graphdef, params, enc, mask, max_len=MAX_LEN, num_beams=1)
    np.testing.assert_array_equal(beam.ids, greedy.ids)
    np.testing.assert_array_equal(beam.lengths, greedy.lengths)
    np.testing.assert_allclose(beam.scores, greedy.scores / greedy.lengths, rtol=1e-5)


@pytest.mark.parametrize("eos_bias", [3.5, 4.0])
def test_beam_search_matches_the_reference(eos_bias):
    graphdef, params, enc, mask, decode = setup(eos_bias=eos_bias)
    out = BEAM(graphdef, params, enc, mask, max_len=MAX_LEN, num_beams=3)
    ids, scores = beam_reference(decode, enc, mask, 3, MAX_LEN)
    np.testing.assert_array_equal(out.ids, ids)
    np.testing.assert_allclose(out.scores, scores, rtol=1e-4)
    greedy = GREEDY(graphdef, params, enc, mask, max_len=MAX_LEN)
    assert np.any(out.ids != greedy.ids), "beams should find something greedy does not"


def constrained(num_units=None, **setup_kw):
    """Model, params, random encoder outputs [C_ROWS, L, D] with padding, and a constraint."""
    graphdef, params, *_ = setup(**setup_kw)
    enc = 3 * jax.random.normal(jax.random.key(7), (C_ROWS, L, CFG.d_model))
    mask = jnp.arange(L) < jnp.array([5, 3, 5, 2, 4, 5, 1, 5])[:, None]
    constraint = decoding.build_constraint(VOCAB, CFG.vocab_size, CFG.eos_id, num_units)
    return graphdef, params, enc, mask, constraint


def with_bias(params, ids, values):
    """A copy of params with the logit bias of `ids` set to `values`."""
    params = jax.tree.map(lambda x: x, params)
    params["logit_bias"] = params["logit_bias"].at[jnp.asarray(ids)].set(values)
    return params


@pytest.mark.parametrize("num_beams", [1, 3])
@pytest.mark.parametrize("eos_bias", [0.0, 8.0])  # 8: the model wants to stop at once
def test_constrained_outputs_always_parse(num_beams, eos_bias):
    graphdef, params, enc, mask, constraint = constrained(eos_bias=eos_bias)
    modes = jnp.array([decoding.BOX, decoding.ACTIONS, decoding.FREE] * 2 + [decoding.BOX] * 2)
    kw = dict(max_len=C_LEN, constraint=constraint, modes=modes)
    if num_beams == 1:
        out = GREEDY(graphdef, params, enc, mask, **kw)
    else:
        out = BEAM(graphdef, params, enc, mask, num_beams=num_beams, **kw)
    ids, lengths, rows = np.asarray(out.ids), np.asarray(out.lengths), decoding.trim(out, 1)
    for i, mode in enumerate(np.asarray(modes)):
        assert np.all(ids[i, lengths[i] :] == CFG.pad_id)
        if mode == decoding.FREE:
            if eos_bias:  # unconstrained, this model stops at once
                assert lengths[i] == 1 and rows[i].size == 0
            continue
        assert ids[i, lengths[i] - 1] == CFG.eos_id
        parse = tokens.ids_to_box if mode == decoding.BOX else tokens.ids_to_actions
        parsed = parse(rows[i], VOCAB)
        assert parsed.ok, (i, parsed.error)


def test_actions_with_a_fixed_number_of_units_and_a_tight_budget():
    graphdef, params, enc, mask, constraint = constrained(num_units=2)
    modes = jnp.full(C_ROWS, decoding.ACTIONS)
    # Exactly two units, even though this model would rather stop at once.
    eager_to_stop = with_bias(params, [CFG.eos_id], 50.0)
    out = GREEDY(
        graphdef, eager_to_stop, enc, mask, max_len=C_LEN, constraint=constraint, modes=modes
    )
    np.testing.assert_array_equal(out.lengths, 16)  # 2 x 7 tokens + separator + EOS
    for row in decoding.trim(out, CFG.eos_id):
        assert tokens.ids_to_actions(row, VOCAB).unwrap().shape == (2, 7)
    # Unbounded units with a model that always wants another one: 20 tokens fit two units but
    # not three (24), so EOS is forced after the second.
    _, _, _, _, unbounded = constrained()
    eager_to_go_on = with_bias(params, [VOCAB.act_sep], 50.0)
    out = GREEDY(
        graphdef, eager_to_go_on, enc, mask, max_len=C_LEN, constraint=unbounded, modes=modes
    )
    np.testing.assert_array_equal(out.lengths, 16)
    for row in decoding.trim(out, CFG.eos_id):
        assert tokens.ids_to_actions(row, VOCAB).unwrap().shape == (2, 7)


@pytest.mark.parametrize("num_beams", [1, 3])
def test_results_do_not_depend_on_how_often_the_stop_rule_is_checked(num_beams):
    # Chunks of 3 and 8 overrun max_len=20 (those steps must change nothing); 64 is one chunk;
    # eos_bias 8 stops the free rows at once, so the loop also ends early on `done`.
    for eos_bias in (0.0, 8.0):
        graphdef, params, enc, mask, constraint = constrained(eos_bias=eos_bias)
        modes = jnp.array([decoding.BOX, decoding.ACTIONS, decoding.FREE] * 2 + [decoding.FREE] * 2)
        fn = decoding.greedy if num_beams == 1 else decoding.beam_search
        kw = {} if num_beams == 1 else {"num_beams": num_beams}
        outs = [
            jax.jit(
                functools.partial(fn, max_len=C_LEN, check_every=every, **kw), static_argnums=0
            )(graphdef, params, enc, mask, constraint=constraint, modes=modes)
            for every in (1, 3, 8, 64)
        ]
        for out in outs[1:]:
            np.testing.assert_array_equal(out.ids, outs[0].ids)
            np.testing.assert_array_equal(out.lengths, outs[0].lengths)
            np.testing.assert_allclose(out.scores, outs[0].scores, rtol=1e-6)
    with pytest.raises(ValueError, match="check_every must be a positive int"):
        fn(graphdef, params, enc, mask, max_len=C_LEN, check_every=0, **kw)


def test_box_constraint_orders_min_and_max():
    # Push the model towards low bins at every step: max tokens must still be >= min tokens.
    graphdef, params, enc, mask, constraint = constrained()
    params = with_bias(params, VOCAB.loc, jnp.linspace(20.0, 0.0, 256))
    modes = jnp.full(C_ROWS, decoding.BOX)
    out = GREEDY(graphdef, params, enc, mask, max_len=C_LEN, constraint=constraint, modes=modes)
    np.testing.assert_array_equal(out.lengths, 7)
    for row in decoding.trim(out, CFG.eos_id):
        box = tokens.ids_to_box(row, VOCAB).unwrap()
        assert np.all(box[:3] <= box[3:])


def test_bad_generation_arguments_are_named():
    graphdef, params, enc, mask, constraint = constrained(num_units=3)
    modes = jnp.full(C_ROWS, decoding.BOX)
    with pytest.raises(ValueError, match="'actions' output, which needs 24 tokens"):
        decoding.greedy(graphdef, params, enc, mask, max_len=20, constraint=constraint, modes=modes)
    with pytest.raises(ValueError, match="without a constraint"):
        decoding.greedy(graphdef, params, enc, mask, max_len=8, modes=modes)
    with pytest.raises(ValueError, match="modes must be in"):
        bad = jnp.full(C_ROWS, 5)
        decoding.greedy(graphdef, params, enc, mask, max_len=30, constraint=constraint, modes=bad)
    with pytest.raises(ValueError, match=r"modes must have shape \[B=8\]"):
        decoding.greedy(
            graphdef, params, enc, mask, max_len=30, constraint=constraint, modes=modes[:3]
        )
    with pytest.raises(ValueError, match="num_beams"):
        decoding.beam_search(graphdef, params, enc, mask, max_len=8, num_beams=0)
    with pytest.raises(ValueError, match="outside the model vocabulary"):
        decoding.build_constraint(VOCAB, 500, CFG.eos_id)
    with pytest.raises(ValueError, match="eos_id=3 is the id of '<loc0>'"):
        decoding.build_constraint(VOCAB, CFG.vocab_size, 3)


def test_generation_lowers_for_cpu_and_tpu():
    graphdef, params, enc, mask, constraint = constrained()
    kw = dict(max_len=C_LEN, constraint=constraint, modes=jnp.zeros(C_ROWS, jnp.int32))
    assert_lowers(GREEDY, graphdef, params, enc, mask, **kw)
    assert_lowers(BEAM, graphdef, params, enc, mask, num_beams=3, **kw)


def test_jitted_generate_traces_once():
    graphdef, params, enc, mask, constraint = constrained()
    modes = jnp.array([decoding.BOX, decoding.ACTIONS, decoding.FREE] * 2 + [decoding.BOX] * 2)
    for num_beams in (1, 3):
        generate = decoding.make_generate(graphdef, max_len=C_LEN, num_beams=num_beams)
        first = generate(params, enc, mask, constraint, modes)
        second = generate(params, enc * 1.5, mask, constraint, modes[::-1])
        assert generate._cache_size() == 1
        assert np.any(np.asarray(first.ids) != np.asarray(second.ids))
