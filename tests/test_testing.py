"""The TPU-lowering assertion itself must be able to fail."""

import jax
import jax.numpy as jnp
import pytest

from vla3d_jax.testing import assert_lowers


def test_assert_lowers_accepts_plain_jax():
    texts = assert_lowers(lambda x: jnp.tanh(x) @ x.T, jax.ShapeDtypeStruct((4, 3), jnp.float32))
    assert set(texts) == {"cpu", "tpu"}
    assert "stablehlo" in texts["tpu"]


def test_assert_lowers_rejects_code_without_a_tpu_path():
    def cpu_and_cuda_only(x):
        return jax.lax.platform_dependent(x, cpu=jnp.sin, cuda=jnp.cos)

    assert_lowers(cpu_and_cuda_only, jnp.ones(3), platforms=("cpu",))
    with pytest.raises(AssertionError, match="does not lower for 'tpu'"):
        assert_lowers(cpu_and_cuda_only, jnp.ones(3))


def test_assert_lowers_rejects_cuda_only_custom_call():
    def cuda_only(x):
        # A custom call that no TPU implements, standing in for a Triton / CUDA kernel.
        return jax.ffi.ffi_call("triton_kernel_call", jax.ShapeDtypeStruct(x.shape, x.dtype))(x)

    with pytest.raises(AssertionError, match="CUDA-only custom call marker 'triton'"):
        assert_lowers(cuda_only, jnp.ones(3))
