"""The projector and the goal span it reads: shapes per modality, masking (nothing outside the
span reaches the conditioning), the span rules, config errors, and TPU lowering."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from vla3d_jax.models.projector import IMAGE, NO_GOAL, PCD, ProjectorConfig, goal_span
from vla3d_jax.testing import assert_lowers

D, B, L = 16, 3, 9
OPEN, CLOSE = (5, 6), (7, 8)  # ids of (<image>, <pcd>) and (</image>, </pcd>)
span_of = jax.jit(goal_span, static_argnums=(2, 3))


class Jitted:
    """The projector called through one jitted function per modality (eager calls dispatch
    every small op on its own, which is slow on CPU)."""

    def __init__(self, module):
        self.module = module
        self.graphdef, self.state = nnx.split(module)
        self.fns = {}

    def __call__(self, states, span, modality, embeds=None):
        if modality not in self.fns:

            def fn(state, states, span, embeds):
                return nnx.merge(self.graphdef, state)(states, span, modality, embeds)

            self.fns[modality] = jax.jit(fn)
        return self.fns[modality](self.state, states, span, embeds)


@pytest.fixture(scope="module")
def projector():
    cfg = ProjectorConfig(num_queries=4, width=16, depth=2, num_heads=2)
    return Jitted(cfg.create(D, {"image": 12, "pcd": 20}, rngs=nnx.Rngs(0)))


def _inputs(seed=0):
    rng = np.random.default_rng(seed)
    states = rng.normal(size=(B, L, D)).astype(np.float32)
    embeds = rng.normal(size=(B, L, D)).astype(np.float32)
    span = np.zeros((B, L), bool)
    span[0, 1:4] = True
    span[1, 2:8] = True  # row 2: an empty span
    return states, embeds, span


def test_shapes_per_modality(projector):
    states, embeds, span = _inputs()
    for modality, dim in (("image", 12), ("pcd", 20)):
        cond, mask = projector(states, span, modality, embeds)
        assert cond.shape == (B, 4, dim) and cond.dtype == jnp.float32
        assert mask.shape == (B, 4) and mask.dtype == jnp.bool_ and bool(mask.all())
        assert np.isfinite(np.asarray(cond)).all()  # the empty span of row 2 too
    with pytest.raises(ValueError, match="no 'depth' head"):
        projector(states, span, "depth", embeds)
    with pytest.raises(ValueError, match="use_embeddings"):
        projector(states, span, "image")
    with pytest.raises(ValueError, match="states"):
        projector(states[..., :8], span, "image", embeds)


def test_nothing_outside_the_span_reaches_the_output(projector):
    states, embeds, span = _inputs()
    base, _ = projector(states, span, "image", embeds)
    noisy_s, noisy_e = states.copy(), embeds.copy()
    noisy_s[~span] = np.nan  # even NaN outside the span must not leak
    noisy_e[~span] = 1e6
    got, _ = projector(noisy_s, span, "image", noisy_e)
    np.testing.assert_array_equal(np.asarray(got), np.asarray(base))
    inside = states.copy()
    inside[0, 2] += 1.0
    moved, _ = projector(inside, span, "image", embeds)
    assert not np.allclose(np.asarray(moved)[0], np.asarray(base)[0])
    np.testing.assert_array_equal(np.asarray(moved)[1:], np.asarray(base)[1:])  # rows independent


def test_goal_span_rules():
    ids = np.array([
        [5, 11, 12, 13, 7, 1, 0, 0, 0],  # <image> a b c </image> eos
        [20, 6, 11, 12, 8, 14, 1, 0, 0],  # text <pcd> a b </pcd> text eos
        [11, 12, 13, 1, 0, 0, 0, 0, 0],  # no goal
        [6, 11, 7, 12, 13, 1, 0, 0, 0],  # <pcd> a </image> b c (never closed) eos
        [5, 7, 11, 1, 0, 0, 0, 0, 0],  # <image></image>: an empty span
    ])  # fmt: skip
    valid = (ids != 0) & (ids != 1)
    span, modality = span_of(ids, valid, OPEN, CLOSE)
    span = np.asarray(span)
    assert np.asarray(modality).tolist() == [IMAGE, PCD, NO_GOAL, PCD, IMAGE]
    assert np.flatnonzero(span[0]).tolist() == [1, 2, 3]
    assert np.flatnonzero(span[1]).tolist() == [2, 3]
    assert not span[2].any() and not span[4].any()
    assert np.flatnonzero(span[3]).tolist() == [1, 2, 3, 4]  # runs to the end of the tokens
    # An opening token at a masked position does not open a span.
    masked = valid.copy()
    masked[0, 0] = False
    span, modality = span_of(ids, masked, OPEN, CLOSE)
    assert int(modality[0]) == NO_GOAL and not bool(span[0].any())


def test_config_errors():
    with pytest.raises(ValueError, match="num_heads"):
        ProjectorConfig(width=30, num_heads=4)
    with pytest.raises(ValueError, match="num_queries"):
        ProjectorConfig(num_queries=0)
    with pytest.raises(ValueError, match="out_dims"):
        ProjectorConfig().create(8, {"audio": 4}, rngs=nnx.Rngs(0))


def test_projector_lowers_for_tpu(projector):
    def fn(state, states, span, embeds):
        return nnx.merge(projector.graphdef, state)(states, span, "pcd", embeds)

    states, embeds, span = _inputs()
    assert_lowers(fn, projector.state, states, span, embeds)
    spec = jax.ShapeDtypeStruct((B, L), jnp.int32), jax.ShapeDtypeStruct((B, L), bool)
    assert_lowers(lambda ids, valid: goal_span(ids, valid, OPEN, CLOSE), *spec)
