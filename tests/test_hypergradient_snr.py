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
