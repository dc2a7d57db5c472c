"""experiments/hypergradient_snr.py: the SNR statistics recover a known signal and noise."""

from __future__ import annotations

import numpy as np
from experiment_scripts import load_experiment


def test_snr_stats_recover_known_signal_and_noise():
    snr = load_experiment("hypergradient_snr")
    rng = np.random.default_rng(0)
    n, d = 4000, 50
    mu = np.zeros(d)
    mu[0] = 2.0                                   # ||E g||^2 = 4
    g = mu + rng.normal(0.0, 1.0, (n, d))         # total noise variance = d = 50
    s = snr.snr_stats(g)
    np.testing.assert_allclose(s["noise_sq"], 50.0, rtol=0.03)
    np.testing.assert_allclose(s["signal_sq"], 4.0, rtol=0.1)
    np.testing.assert_allclose(s["snr_single"], 4.0 / 50.0, rtol=0.1)
    np.testing.assert_allclose(s["estimates_for_snr_1"], 12.5, rtol=0.1)
    # Pure noise: the signal estimate is ~0 and independent estimates are ~orthogonal.
    z = snr.snr_stats(rng.normal(0.0, 1.0, (n, d)))
    assert abs(z["signal_sq"]) < 0.1 and abs(z["mean_pairwise_cosine"]) < 0.01
    # Noise-free: every estimate points the same way.
    same = snr.snr_stats(np.tile(mu, (5, 1)))
    assert same["mean_pairwise_cosine"] > 0.999 and same["snr_single"] == float("inf")


def test_flat_concatenates_batched_leaves():
    snr = load_experiment("hypergradient_snr")
    tree = {"a": np.ones((3, 2, 2)), "b": np.zeros((3, 5))}
    assert snr.flat(tree).shape == (3, 9)


def test_shift_component_is_the_mean_surrogate_weight_over_alpha():
    """g's output-bias component is E[gamma^k (Lam^r_k - kappa Lam^c_k)] / alpha (the gradient of
    the surrogate along a constant shift of r_theta), at theta_0 and at a trained-looking theta."""
    import jax

    from utility_jax.improve.hypergradient import SurrogateBatch, surrogate_hypergradient
    from utility_jax.improve.shaping import ShapingNet, shaping_init, shaping_reward

    snr = load_experiment("hypergradient_snr")
    net = ShapingNet()
    rng = np.random.default_rng(1)
    batch = SurrogateBatch(*(np.asarray(rng.normal(size=(7, 32)), np.float32) for _ in range(6)))
    kappa, alpha = 0.3, 0.7
    weight = batch.disc * (batch.lam_r - kappa * batch.lam_c)
    theta0 = shaping_init(net, jax.random.PRNGKey(0))
    moved = jax.tree_util.tree_map(lambda x: x + 0.1 * np.ones_like(x), theta0)
    for theta in (theta0, moved):
        g = surrogate_hypergradient(lambda th, r, rh: shaping_reward(net, th, r, rh), theta,
                                    batch, kappa, alpha)
        np.testing.assert_allclose(snr.shift_component(g), weight.mean() / alpha, rtol=1e-5)
    stacked = jax.tree_util.tree_map(lambda x: np.stack([x, 2 * x]), theta0)
    assert snr.shift_component(stacked).shape == (2,)
    s = snr.shift_stats(np.array([1.0, -1.0, 3.0]))
    assert s["mean"] == 1.0 and s["positive_fraction"] == 2 / 3


def test_mean_baseline_removes_exactly_the_constant_shift_component():
    """baseline="mean": g's output-bias component is 0, and g equals the gradient of the
    surrogate whose weights are centred by hand (so only the level of r_theta is dropped); an
    unknown baseline raises."""
    import jax
    import jax.numpy as jnp
    import pytest

    from utility_jax.improve.hypergradient import SurrogateBatch, surrogate_hypergradient
    from utility_jax.improve.shaping import ShapingNet, shaping_init, shaping_reward

    snr = load_experiment("hypergradient_snr")
    net = ShapingNet()
    rng = np.random.default_rng(2)
    batch = SurrogateBatch(*(np.asarray(rng.normal(size=(5, 16)), np.float32) for _ in range(6)))
    batch = batch._replace(lam_r=batch.lam_r + 3.0)  # weights of nonzero mean
    kappa, alpha = 0.2, 0.5
    theta = jax.tree_util.tree_map(lambda x: x + 0.1, shaping_init(net, jax.random.PRNGKey(3)))

    def reward(th, r, rh):
        return shaping_reward(net, th, r, rh)

    plain = surrogate_hypergradient(reward, theta, batch, kappa, alpha)
    centred = surrogate_hypergradient(reward, theta, batch, kappa, alpha, baseline="mean")
    assert abs(float(snr.shift_component(plain))) > 1e-2
    np.testing.assert_allclose(snr.shift_component(centred), 0.0, atol=1e-6)
    w = batch.disc * (batch.lam_r - kappa * batch.lam_c)
    w = w - w.mean()
    by_hand = jax.grad(lambda th: jnp.mean(reward(th, batch.r, batch.r_hat) * w) / alpha)(theta)
    leaves = zip(jax.tree_util.tree_leaves(centred), jax.tree_util.tree_leaves(by_hand),
                 strict=True)
    for a, b in leaves:
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)
    with pytest.raises(ValueError, match="unknown hypergradient baseline"):
        surrogate_hypergradient(reward, theta, batch, kappa, alpha, baseline="median")
