"""The kernel census reads launches per loop body from optimised HLO (here a CPU compile; the
H100 compile itself needs the `kernels` extra and is not run in the tests)."""

import jax
import jax.numpy as jnp
import pytest

from experiments import kernel_census


def compiled_hlo(products: int) -> str:
    """A while loop whose body does `products` independent matrix products of a carried x."""

    def body(_, x):
        return sum(jnp.tanh(x * (k + 1.0)) @ x for k in range(products))

    fn = jax.jit(lambda x: jax.lax.fori_loop(0, jnp.int32(x.shape[0]), body, x))
    return fn.lower(jnp.ones((64, 64))).compile().as_text()


def test_counts_launches_per_loop_body():
    one, three = (kernel_census.census(compiled_hlo(n)) for n in (1, 3))
    assert len(one["loops"]) == len(three["loops"]) == 1
    a, b = one["loops"][0], three["loops"][0]
    assert a["launches"] >= 2 and b["launches"] > a["launches"]  # 2 more products at least
    assert sum(b["by_kind"].values()) == b["launches"]
    assert one["entry"]["launches"] >= 0 and "body" in one["entry"]


def test_large_launches_and_shapes():
    assert kernel_census._dims("(f32[2,3]{1,0}, s32[])") == ["2,3", ""]
    hlo = jax.jit(lambda x: jnp.sin(x) * 2).lower(jnp.ones((1024, 1025))).compile().as_text()
    assert kernel_census.census(hlo)["entry"]["large_launches"] >= 1
    hlo = jax.jit(lambda x: jnp.sin(x) * 2).lower(jnp.ones((8, 8))).compile().as_text()
    assert kernel_census.census(hlo)["entry"]["large_launches"] == 0


def test_refuses_text_without_an_entry():
    with pytest.raises(ValueError, match="one ENTRY computation"):
        kernel_census.census("HloModule m\n%f (a: f32[]) -> f32[] {\n}\n")
