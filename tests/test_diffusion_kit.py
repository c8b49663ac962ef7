"""Diffusion schedules, losses and samplers: closed forms, round trips, oracles, guidance."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vla3d_jax.models.diffusion import losses, samplers, schedules
from vla3d_jax.testing import assert_lowers

# ------------------------------------------------------------------------------------ schedules


@pytest.mark.parametrize("name", ["linear", "scaled_linear", "cosine"])
def test_alphas_cumprod_decrease_inside_unit_interval(name):
    s = schedules.make(name, 1000)
    abar = np.asarray(s.alphas_cumprod)
    assert s.num_train_steps == 1000 and abar.shape == (1000,)
    assert np.all(np.diff(abar) < 0)
    assert 0 < abar[-1] < abar[0] < 1
    np.testing.assert_allclose(abar, np.cumprod(1 - np.asarray(s.betas, np.float64)), rtol=1e-4)


def test_linear_schedules_match_diffusers_values():
    lin = schedules.linear(1000)
    np.testing.assert_allclose(np.asarray(lin.betas)[[0, -1]], [1e-4, 0.02], rtol=1e-6)
    # DDPM's terminal alpha-bar and Stable Diffusion's (sqrt(abar_T) = 0.0682).
    np.testing.assert_allclose(lin.alphas_cumprod[-1], 4.0358e-5, rtol=1e-4)
    sd = schedules.scaled_linear(1000)
    np.testing.assert_allclose(np.sqrt(sd.alphas_cumprod[-1]), 0.0682, atol=2e-4)
    root = np.sqrt(np.asarray(sd.betas, np.float64))
    np.testing.assert_allclose(np.diff(root), (0.012**0.5 - 0.00085**0.5) / 999, rtol=1e-4)


def test_cosine_matches_closed_form():
    T = 1024
    s = schedules.cosine(T)
    f = lambda u: np.cos((u + 0.008) / 1.008 * np.pi / 2) ** 2  # noqa: E731
    t = np.arange(T - 1)  # the last beta is capped at 0.999
    np.testing.assert_allclose(s.alphas_cumprod[: T - 1], f((t + 1) / T) / f(0.0), rtol=2e-5)
    assert float(s.betas[-1]) == pytest.approx(0.999)
    assert float(s.betas.max()) <= 0.999 + 1e-7


def test_add_noise_with_known_alphas():
    s = schedules.from_betas(np.array([0.1, 0.2, 0.5]))
    np.testing.assert_allclose(s.alphas_cumprod, [0.9, 0.72, 0.36], rtol=1e-6)
    x0 = jnp.array([[1.0, 2.0], [3.0, 4.0]])
    noise = jnp.array([[0.5, -1.0], [2.0, 0.0]])
    t = jnp.array([0, 2])
    expected = np.array(
        [np.sqrt(0.9) * x0[0] + np.sqrt(0.1) * noise[0], 0.6 * x0[1] + 0.8 * noise[1]]
    )
    np.testing.assert_allclose(s.add_noise(x0, noise, t), expected, rtol=1e-6)
    np.testing.assert_allclose(s.snr(t), [9.0, 0.36 / 0.64], rtol=1e-5)


def test_v_eps_x0_conversions_round_trip():
    s = schedules.cosine(1024)
    k1, k2 = jax.random.split(jax.random.key(0))
    x0 = jax.random.normal(k1, (5, 7, 3))
    noise = jax.random.normal(k2, (5, 7, 3))
    t = jnp.array([0, 10, 500, 900, 1000])
    x_t = s.add_noise(x0, noise, t)
    v = s.v_target(x0, noise, t)
    np.testing.assert_allclose(s.predict_x0_from_eps(x_t, noise, t), x0, atol=2e-3)
    np.testing.assert_allclose(s.predict_eps_from_x0(x_t, x0, t), noise, atol=2e-3)
    np.testing.assert_allclose(s.predict_eps_from_v(x_t, v, t), noise, atol=1e-5)
    np.testing.assert_allclose(s.predict_x0_from_v(x_t, v, t), x0, atol=1e-5)
    for kind, pred in (("epsilon", noise), ("v_prediction", v)):
        x0_hat, eps_hat = s.split_prediction(x_t, pred, t, kind)
        np.testing.assert_allclose(x0_hat, x0, atol=2e-3)
        np.testing.assert_allclose(eps_hat, noise, atol=1e-5)


def test_schedule_rejects_bad_input():
    s = schedules.linear(10)
    with pytest.raises(ValueError, match="t must have shape"):
        s.add_noise(jnp.zeros((2, 3)), jnp.zeros((2, 3)), jnp.zeros((3,), int))
    with pytest.raises(ValueError, match="betas must lie"):
        schedules.from_betas(np.array([0.1, 1.0]))
    with pytest.raises(ValueError, match="schedule must be one of"):
        schedules.make("quadratic", 10)
    with pytest.raises(ValueError, match="prediction_type"):
        s.split_prediction(jnp.zeros((1, 2)), jnp.zeros((1, 2)), jnp.zeros((1,), int), "sample")


# ------------------------------------------------------------------------------------ losses


def test_loss_ignores_masked_entries():
    s = schedules.cosine(100)
    k1, k2, k3 = jax.random.split(jax.random.key(1), 3)
    x0 = jax.random.normal(k1, (2, 6, 3))
    noise = jax.random.normal(k2, (2, 6, 3))
    pred = jax.random.normal(k3, (2, 6, 3))
    t = jnp.array([3, 70])
    point_mask = jnp.array([[1, 1, 0, 1, 0, 0], [0, 1, 1, 1, 1, 1]], bool)
    garbage = jnp.where(point_mask[..., None], pred, 1e6)
    loss, metrics = losses.denoising_loss(s, garbage, x0, noise, t, mask=point_mask)
    keep = np.asarray(point_mask)
    expected = np.mean((np.asarray(pred) - np.asarray(noise))[keep] ** 2)
    np.testing.assert_allclose(loss, expected, rtol=1e-5)
    assert float(metrics["mask_fraction"]) == pytest.approx(keep.mean())
    # A per-element mask, and the float32 result from bfloat16 predictions.
    element_mask = jnp.zeros((2, 6, 3), bool).at[:, :, 0].set(True)
    loss_e, _ = losses.denoising_loss(
        s, jnp.where(element_mask, pred, -1e6), x0, noise, t, mask=element_mask
    )
    np.testing.assert_allclose(loss_e, np.mean((pred - noise)[..., 0] ** 2), rtol=1e-5)
    loss_bf16, _ = losses.denoising_loss(s, pred.astype(jnp.bfloat16), x0, noise, t)
    assert loss_bf16.dtype == jnp.float32
    zero, _ = losses.denoising_loss(s, pred, x0, noise, t, mask=jnp.zeros((2, 6), bool))
    assert float(zero) == 0.0


def test_v_prediction_loss_targets_velocity():
    s = schedules.cosine(100)
    x0 = jnp.ones((2, 4))
    noise = jnp.ones((2, 4))
    t = jnp.array([10, 90])
    v = s.v_target(x0, noise, t)
    loss_v, _ = losses.denoising_loss(s, v, x0, noise, t, "v_prediction")
    loss_eps, _ = losses.denoising_loss(s, v, x0, noise, t, "epsilon")
    assert float(loss_v) == 0.0 and float(loss_eps) > 0.1
    with pytest.raises(ValueError, match="mask must have shape"):
        losses.denoising_loss(s, v, x0, noise, t, mask=jnp.ones((4,), bool))


# ------------------------------------------------------------------------------------ samplers


def test_timesteps_leading_and_trailing():
    np.testing.assert_array_equal(samplers.timesteps(1000, 50), np.arange(0, 1000, 20)[::-1])
    np.testing.assert_array_equal(samplers.timesteps(1000, 4, steps_offset=1), [751, 501, 251, 1])
    np.testing.assert_array_equal(samplers.timesteps(1000, 4, "trailing"), [999, 749, 499, 249])
    with pytest.raises(ValueError, match="past the schedule"):
        samplers.timesteps(10, 10, steps_offset=1)
    with pytest.raises(ValueError, match="num_steps"):
        samplers.timesteps(10, 11)
    with pytest.raises(ValueError, match="SamplerConfig.kind"):
        samplers.SamplerConfig(kind="euler")


def _oracle(schedule, x0, prediction_type):
    """A perfect denoiser for data that is always x0."""

    def model_fn(x_t, t):
        eps = schedule.predict_eps_from_x0(x_t, x0, t)
        if prediction_type == "epsilon":
            return eps
        return schedule.v_target(x0, eps, t)

    return model_fn


@pytest.mark.parametrize("prediction_type", ["epsilon", "v_prediction"])
def test_samplers_with_oracle_recover_x0(prediction_type):
    s = schedules.cosine(1024)
    x0 = jax.random.uniform(jax.random.key(2), (3, 16, 6), minval=-1, maxval=1)
    x_T = jax.random.normal(jax.random.key(3), x0.shape)
    model_fn = _oracle(s, x0, prediction_type)
    rng = jax.random.key(4)
    ddim = samplers.ddim_sample(
        model_fn, s, x_T, rng, num_steps=16, prediction_type=prediction_type
    )
    ddpm = samplers.ddpm_sample(
        model_fn, s, x_T, rng, num_steps=16, prediction_type=prediction_type
    )
    np.testing.assert_allclose(ddim, x0, atol=1e-4)
    np.testing.assert_allclose(ddpm, x0, atol=1e-4)


def test_ddim_eta_zero_is_deterministic():
    s = schedules.linear(200)
    model_fn = lambda x, t: 0.1 * x + 0.001 * t[:, None]  # noqa: E731
    x_T = jax.random.normal(jax.random.key(5), (4, 8))
    run = jax.jit(
        lambda rng, eta: samplers.ddim_sample(model_fn, s, x_T, rng, num_steps=10, eta=eta),
        static_argnums=1,
    )
    a, b = run(jax.random.key(0), 0.0), run(jax.random.key(1), 0.0)
    np.testing.assert_array_equal(a, b)
    c, d = run(jax.random.key(0), 1.0), run(jax.random.key(1), 1.0)
    assert float(jnp.abs(c - d).max()) > 1e-3


@pytest.mark.parametrize("kind", ["ddim", "ddpm"])
def test_samplers_draw_gaussian_data_distribution(kind):
    """With the exact denoiser of x0 ~ N(mu, sigma^2), samples have that mean and spread.

    Both under-disperse with few steps (DDIM: std 0.27 at 50 steps; DDPM's fixed small variance
    leaves out the uncertainty of x0 given x_t), so this runs every training step."""
    s = schedules.linear(1000)
    mu, sigma = 0.7, 0.3

    def model_fn(x_t, t):  # E[eps | x_t] for Gaussian data, in closed form
        abar = s.alphas_cumprod[t][:, None]
        mean_x0 = mu + jnp.sqrt(abar) * sigma**2 * (x_t - jnp.sqrt(abar) * mu) / (
            abar * sigma**2 + 1 - abar
        )
        return s.predict_eps_from_x0(x_t, mean_x0, t)

    x_T = jax.random.normal(jax.random.key(6), (4096, 1))
    cfg = samplers.SamplerConfig(kind=kind, num_steps=1000)
    x0 = jax.jit(lambda x, r: samplers.sample(cfg, model_fn, s, x, r))(x_T, jax.random.key(7))
    assert float(jnp.mean(x0)) == pytest.approx(mu, abs=0.015)
    assert float(jnp.std(x0)) == pytest.approx(sigma, abs=0.015)


def _reference_sampler(kind, model_fn, abar, x, rng, num_steps):
    """diffusers' DDIMScheduler (eta 0, set_alpha_to_one) / DDPMScheduler ("fixed_small") steps,
    one at a time in float64, drawing step i's noise as the sampler does (fold_in(rng, i))."""
    abar = np.asarray(abar, np.float64)
    T = abar.size
    x = np.asarray(x, np.float64)
    for i, t in enumerate(np.arange(num_steps)[::-1] * (T // num_steps)):
        prev = t - T // num_steps
        a_t, a_prev = abar[t], abar[prev] if prev >= 0 else 1.0
        eps = np.asarray(model_fn(jnp.asarray(x, jnp.float32), jnp.full((x.shape[0],), t)))
        x0 = (x - np.sqrt(1 - a_t) * eps) / np.sqrt(a_t)
        if kind == "ddim":
            x = np.sqrt(a_prev) * x0 + np.sqrt(1 - a_prev) * eps
            continue
        beta = 1 - a_t / a_prev
        mean = np.sqrt(a_prev) * beta / (1 - a_t) * x0
        mean += np.sqrt(a_t / a_prev) * (1 - a_prev) / (1 - a_t) * x
        noise = np.asarray(jax.random.normal(jax.random.fold_in(rng, i), x.shape))
        x = mean + (np.sqrt((1 - a_prev) / (1 - a_t) * beta) * noise if t > 0 else 0.0)
    return x


@pytest.mark.parametrize("kind", ["ddim", "ddpm"])
def test_samplers_match_step_by_step_reference(kind):
    s = schedules.scaled_linear(1000)
    model_fn = lambda x, t: jnp.tanh(x) * (0.5 + t[:, None] / 2000.0)  # noqa: E731
    x_T = jax.random.normal(jax.random.key(9), (3, 5))
    rng = jax.random.key(10)
    cfg = samplers.SamplerConfig(kind=kind, num_steps=10)
    got = jax.jit(lambda x, r: samplers.sample(cfg, model_fn, s, x, r))(x_T, rng)
    want = _reference_sampler(kind, model_fn, s.alphas_cumprod, x_T, rng, 10)
    np.testing.assert_allclose(got, want, rtol=2e-4, atol=2e-4)


def _toy_denoiser(calls):
    def denoise(x_t, t, cond):
        calls.append(x_t.shape[0])
        per_sample = lambda v: v.reshape((-1,) + (1,) * (x_t.ndim - 1))  # noqa: E731
        return x_t * per_sample(cond["a"]) + cond["b"] + 0.01 * per_sample(t)

    return denoise


def test_guidance_scale_one_equals_conditional():
    calls = []
    denoise = _toy_denoiser(calls)
    x = jnp.arange(6.0).reshape(3, 2)
    t = jnp.array([1, 2, 3])
    full = {"a": jnp.array([1.0, 2.0, 3.0]), "b": jnp.ones((3, 2))}
    image = {"a": jnp.array([0.5, 0.5, 0.5]), "b": jnp.zeros((3, 2))}
    none = {"a": jnp.zeros(3), "b": -jnp.ones((3, 2))}
    e_full, e_image, e_none = (denoise(x, t, c) for c in (full, image, none))
    calls.clear()

    single = samplers.guided(denoise, full, none, 1.0)(x, t)
    np.testing.assert_allclose(single, e_full, rtol=1e-6)
    assert calls == [6]  # both branches in one batched call
    np.testing.assert_allclose(
        samplers.guided(denoise, full, none, 2.5)(x, t), e_none + 2.5 * (e_full - e_none), rtol=1e-6
    )
    calls.clear()
    two = samplers.guided_two_scale(denoise, full, image, none, 1.0, 1.0)(x, t)
    np.testing.assert_allclose(two, e_full, rtol=1e-6)
    assert calls == [9]
    guided = samplers.guided_two_scale(denoise, full, image, none, 1.5, 7.0)(x, t)
    expected = e_none + 1.5 * (e_image - e_none) + 7.0 * (e_full - e_image)
    np.testing.assert_allclose(guided, expected, rtol=1e-6)
    np.testing.assert_allclose(samplers.conditional(denoise, full)(x, t), e_full)
    with pytest.raises(ValueError, match="one pytree structure"):
        samplers.guided(denoise, full, {"a": none["a"]}, 2.0)


def _guided_ddim(x_T, rng, scale, kind="ddim"):
    s = schedules.cosine(64)
    denoise = _toy_denoiser([])
    cond = {"a": jnp.full((x_T.shape[0],), 0.2), "b": jnp.ones(x_T.shape)}
    uncond = {"a": jnp.zeros((x_T.shape[0],)), "b": jnp.zeros(x_T.shape)}
    model_fn = samplers.guided(denoise, cond, uncond, scale)
    cfg = samplers.SamplerConfig(kind=kind, num_steps=8, eta=0.5, clip_x0=3.0)
    return samplers.sample(cfg, model_fn, s, x_T, rng, "v_prediction")


@pytest.mark.parametrize("kind", ["ddim", "ddpm"])
def test_guided_samplers_lower_for_cpu_and_tpu(kind):
    x_T = jax.ShapeDtypeStruct((2, 5, 3), jnp.float32)
    rng = jax.eval_shape(lambda: jax.random.key(0))
    scale = jax.ShapeDtypeStruct((), jnp.float32)
    assert_lowers(functools.partial(_guided_ddim, kind=kind), x_T, rng, scale)


def test_guided_sampler_traces_once_over_scales_and_batches():
    traces = []

    def counted(x_T, rng, scale):
        traces.append(x_T.shape)
        return _guided_ddim(x_T, rng, scale)

    run = jax.jit(counted)
    x_T = jax.random.normal(jax.random.key(8), (3, 4, 2))
    out_a = run(x_T, jax.random.key(0), 1.0)
    out_b = run(x_T, jax.random.key(0), 4.0)
    assert len(traces) == 1 and bool(jnp.all(jnp.isfinite(out_a)))
    assert float(jnp.abs(out_a - out_b).max()) > 1e-3
    assert run(x_T[:1], jax.random.key(0), 1.0).shape == (1, 4, 2)
