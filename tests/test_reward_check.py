"""experiments/reward_check.py: the statistics of r_hat against r (the rollouts need a bundle of
an explained MJX run, so the script's whole run is a device-bundle probe, not a test)."""

from __future__ import annotations

import numpy as np
import pytest
from experiment_scripts import load_experiment

rc = load_experiment("reward_check")


def test_a_shaped_copy_of_r_correlates_fully_and_ranks_like_r():
    rng = np.random.default_rng(0)
    r_d, r_p = rng.normal(3.0, 1.0, 200), rng.normal(0.0, 0.2, 200)
    st = rc.reward_stats(r_d, 2.0 * r_d - 1.0, r_p, 2.0 * r_p - 1.0)
    assert st["corr_demos"] == pytest.approx(1.0) and st["corr_pi_hat"] == pytest.approx(1.0)
    assert st["corr_pooled"] == pytest.approx(1.0)
    assert st["gap_r"] == pytest.approx(np.mean(r_d) - np.mean(r_p))
    assert st["gap_r_hat"] == pytest.approx(2.0 * st["gap_r"])
    assert st["ranks_like_r"]
    assert st["r_hat_demos"] == pytest.approx(2.0 * np.mean(r_d) - 1.0)


def test_a_reward_that_prefers_the_learner_is_flagged_and_a_constant_has_no_correlation():
    rng = np.random.default_rng(1)
    r_d, r_p = rng.normal(3.0, 1.0, 100), rng.normal(0.0, 1.0, 100)
    st = rc.reward_stats(r_d, -r_d, r_p, -r_p)
    assert not st["ranks_like_r"] and st["corr_pooled"] == pytest.approx(-1.0)
    flat = rc.reward_stats(r_d, np.ones(100), r_p, np.ones(100))
    assert flat["corr_demos"] is None and flat["corr_pooled"] is None
    assert not flat["ranks_like_r"]  # no gap under r_hat: not the same ranking
