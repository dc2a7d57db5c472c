"""The three hypergradients of dJ_r(pi_{lam*(theta);theta})/dtheta against finite differences."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.flatten_util import ravel_pytree

from utility_jax.tabular import evaluation as ev
from utility_jax.tabular import hypergradient as hg
from utility_jax.tabular import soft
from utility_jax.tabular.mdp import make_mdp, one_hot_features, random_mdp, sample_trajectories
from utility_jax.tabular.shaping import mlp_shaping

S, A, GAMMA = 6, 3, 0.9
FD_STEP = 1e-5
TOL = 1e-6
METHODS = ("lemma2", "surrogate", "implicit")


@pytest.fixture(autouse=True)
def x64():
    with jax.enable_x64(True):
        yield


def _problem(seed, active):
    """Random MDP, r_hat, linear r_theta = theta . [r, r - r_hat, one-hot(s, a)] at a generic
    theta, cost on 3 pairs and a budget making the constraint active (lam* > 0) or slack."""
    mdp = random_mdp(jax.random.PRNGKey(seed), S, A, GAMMA)
    r_hat = jax.random.uniform(jax.random.PRNGKey(10 + seed), (S, A))
    phi = jnp.concatenate([jnp.stack([mdp.r, mdp.r - r_hat], -1), one_hot_features(S, A)], -1)
    theta = jnp.zeros(phi.shape[-1]).at[0].set(1.0) + \
        0.3 * jax.random.normal(jax.random.PRNGKey(20 + seed), (phi.shape[-1],))
    idx = jax.random.choice(jax.random.PRNGKey(30 + seed), S * A, (3,), replace=False)
    c = jnp.zeros(S * A).at[idx].set(1.0).reshape(S, A)
    pi0 = jnp.exp(soft.soft_policy(soft.solve_soft_q(mdp, phi @ theta)))
    b = (0.5 if active else 1.5) * ev.expected_return(mdp, pi0, c)
    return mdp, phi, theta, c, b


@jax.jit
def _all_gradients(mdp, phi, theta, c, b):
    """lam*(theta) and the three hypergradients in one compiled program."""
    def reward_fn(t):
        return phi @ t

    grads = {m: hg.exact_hypergradient(mdp, reward_fn, theta, c, b, method=m) for m in METHODS}
    lam, logpi = hg.exact_lower_level(mdp, phi @ theta, c, b)
    # Lemma 2 with the C_pi term dropped (lam -> 0 disables it), for the negative control
    grads["lemma2_without_c_pi"] = hg.hypergradient_lemma2(mdp, reward_fn, theta, c, 0.0, logpi)
    return lam, grads


@jax.jit
def _central_difference(mdp, phi, theta, c, b):
    E = FD_STEP * jnp.eye(theta.shape[0])
    F = jax.vmap(lambda d: hg.upper_objective(mdp, lambda t: phi @ t, theta + d, c, b))
    return (F(E) - F(-E)) / (2 * FD_STEP)


def _rel(g, ref):
    return float(jnp.linalg.norm(g - ref) / jnp.linalg.norm(ref))


@pytest.mark.parametrize("active", [True, False], ids=["active", "slack"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_hypergradients_match_central_differences(seed, active, record_property):
    """(a) Lemma 2 with C_pi, (b) the exact trajectory surrogate and (c) implicit
    differentiation all equal the central finite difference to relative error <= 1e-6."""
    mdp, phi, theta, c, b = _problem(seed, active)
    lam, grads = _all_gradients(mdp, phi, theta, c, b)
    assert (float(lam) > 1e-3) if active else (float(lam) == 0.0), lam
    fd = _central_difference(mdp, phi, theta, c, b)
    assert float(jnp.linalg.norm(fd)) > 1e-2
    errs = {m: _rel(grads[m], fd) for m in METHODS}
    print(f"seed {seed} {'active' if active else 'slack'} (lam* = {float(lam):.4f}): " +
          ", ".join(f"{m} {e:.2e}" for m, e in errs.items()))
    for method, err in errs.items():
        record_property(f"rel_err_{method}", err)
        assert err <= TOL, (method, err)
    # the three are the same quantity: they agree far below the finite-difference error
    assert _rel(grads["surrogate"], grads["lemma2"]) <= 1e-11
    assert _rel(grads["implicit"], grads["lemma2"]) <= 1e-11


@pytest.mark.parametrize("active", [True, False], ids=["active", "slack"])
def test_hypergradients_match_central_differences_in_a_terminating_mdp(active):
    """Episodes that end (hopper, walker2d and ant terminate when they fall): P(.|s, a) sums to
    1 - p_term(s, a), and no reward, shaped or not, is paid after the end. There a constant
    offset of r_theta changes the policy (a negative one makes ending early pay), so theta
    carries an offset feature; all three hypergradients still equal the finite difference, and
    the offset's component is far from 0 (without the ends it is 0 to 1e-9: a constant shift
    leaves the soft-optimal policy unchanged)."""
    base = random_mdp(jax.random.PRNGKey(3), S, A, GAMMA)
    p_term = jax.random.uniform(jax.random.PRNGKey(43), (S, A), minval=0.05, maxval=0.5)
    mdp = make_mdp(base.P * (1.0 - p_term)[..., None], base.P0, base.r, base.gamma)
    r_hat = jax.random.uniform(jax.random.PRNGKey(13), (S, A))
    phi = jnp.stack([mdp.r, mdp.r - r_hat, jnp.ones((S, A))], -1)  # (r, r - r_hat, offset)
    theta = jnp.array([1.0, 0.0, 0.0]) + 0.3 * jax.random.normal(jax.random.PRNGKey(23), (3,))
    c = jnp.zeros(S * A).at[jnp.array([2, 9, 14])].set(1.0).reshape(S, A)
    pi0 = jnp.exp(soft.soft_policy(soft.solve_soft_q(mdp, phi @ theta)))
    b = (0.5 if active else 1.5) * ev.expected_return(mdp, pi0, c)
    lam, grads = _all_gradients(mdp, phi, theta, c, b)
    assert (float(lam) > 1e-3) if active else (float(lam) == 0.0), lam
    fd = _central_difference(mdp, phi, theta, c, b)
    assert abs(float(fd[2])) > 0.1 * float(jnp.linalg.norm(fd)), fd  # the offset matters
    for method in METHODS:
        assert _rel(grads[method], fd) <= TOL, (method, _rel(grads[method], fd))


def test_lemma2_without_c_pi_is_wrong_when_active():
    """The C_pi term matters: dropping it (lam -> 0 in the formula) breaks the active case,
    so the test above can fail."""
    mdp, phi, theta, c, b = _problem(0, True)
    lam, grads = _all_gradients(mdp, phi, theta, c, b)
    fd = _central_difference(mdp, phi, theta, c, b)
    assert float(lam) > 0
    assert _rel(grads["lemma2"], fd) <= TOL
    assert _rel(grads["lemma2_without_c_pi"], fd) > 1e-2


def test_mlp_shaping_hypergradients_match_directional_differences():
    """Same check for the MLP r_theta(r, r - r_hat) along random directions in parameter space."""
    mdp = random_mdp(jax.random.PRNGKey(5), S, A, GAMMA)
    r_hat = jax.random.uniform(jax.random.PRNGKey(6), (S, A))
    model = mlp_shaping(mdp.r, r_hat, jax.random.PRNGKey(7), hidden=8)
    theta = model.init()
    flat, unravel = ravel_pytree(theta)
    flat = flat + 0.3 * jax.random.normal(jax.random.PRNGKey(8), flat.shape)
    theta = unravel(flat)
    idx = jnp.array([1, 7, 12])
    c = jnp.zeros(S * A).at[idx].set(1.0).reshape(S, A)
    pi0 = jnp.exp(soft.soft_policy(soft.solve_soft_q(mdp, model.apply(theta))))
    b = 0.5 * ev.expected_return(mdp, pi0, c)
    V = jax.random.normal(jax.random.PRNGKey(9), (3, flat.shape[0]))
    V = V / jnp.linalg.norm(V, axis=1, keepdims=True)

    @jax.jit
    def run(flat):
        F = jax.vmap(lambda d: hg.upper_objective(mdp, model.apply, unravel(flat + d), c, b))
        fd = (F(FD_STEP * V) - F(-FD_STEP * V)) / (2 * FD_STEP)
        th = unravel(flat)
        grads = {m: V @ ravel_pytree(hg.exact_hypergradient(mdp, model.apply, th, c, b, method=m))[0]
                 for m in METHODS}
        return hg.exact_lower_level(mdp, model.apply(th), c, b)[0], fd, grads

    lam, fd, grads = run(flat)
    assert float(lam) > 0
    errs = {m: _rel(grads[m], fd) for m in METHODS}
    print("MLP r_theta (active): " + ", ".join(f"{m} {e:.2e}" for m, e in errs.items()))
    for method, err in errs.items():
        assert err <= TOL, (method, err)


def test_surrogate_identity_and_lemma2_form():
    """E_psi[(Q_f - V_f) Q_g] = E[sum_k gamma^k f_k Lam^g_k] for arbitrary f, g and policy."""
    mdp = random_mdp(jax.random.PRNGKey(11), S, A, GAMMA)
    pi = jax.nn.softmax(jax.random.normal(jax.random.PRNGKey(12), (S, A)), 1)
    f, g = jax.random.normal(jax.random.PRNGKey(13), (2, S, A))
    Qf, Vf = ev.q_value(mdp, pi, f)
    Qg, _ = ev.q_value(mdp, pi, g)
    lhs = jnp.sum(ev.occupancy(mdp, pi) * (Qf - Vf[:, None]) * Qg)
    M = hg.lambda_weighted_occupancy(mdp, pi, ev.advantage(mdp, pi, g))
    np.testing.assert_allclose(jnp.sum(f * M), lhs, rtol=1e-10)


def test_sampled_surrogate_agrees_with_exact_surrogate():
    """The Monte-Carlo surrogate on sampled on-policy trajectories (what the deep code computes)
    converges to the exact one: every component within 5 standard errors."""
    mdp, phi, theta, c, b = _problem(1, True)
    lam, logpi = hg.exact_lower_level(mdp, phi @ theta, c, b)
    pi = jnp.exp(logpi)
    exact = hg.hypergradient_surrogate(mdp, lambda t: phi @ t, theta, c, lam, logpi)
    traj = sample_trajectories(jax.random.PRNGKey(0), mdp, pi, 10000, 120)
    adv_r, adv_c = ev.advantage(mdp, pi, mdp.r), ev.advantage(mdp, pi, c)
    est, kappa = hg.surrogate_hypergradient_from_trajectories(
        lambda t: phi @ t, theta, traj, mdp.gamma, c, adv_r, adv_c, lam)
    _, kappa_exact = hg.surrogate_weights(mdp, pi, c, lam)
    # per-trajectory contributions (kappa fixed at its estimate) give the standard error
    s, a = traj.states, traj.actions
    disc = mdp.gamma ** jnp.arange(s.shape[1])
    W = disc * (jnp.cumsum(adv_r[s, a], 1) - kappa * jnp.cumsum(adv_c[s, a], 1))
    m = s.shape[0]
    per_sa = jnp.zeros((m, S * A)).at[jnp.arange(m)[:, None], s * A + a].add(W)
    per = per_sa @ phi.reshape(S * A, -1)
    se = jnp.std(per, axis=0) / jnp.sqrt(per.shape[0])
    assert float(jnp.max(jnp.abs(est - exact) / (se + 1e-12))) <= 5.0
    np.testing.assert_allclose(kappa, kappa_exact, rtol=0.1)
    assert _rel(est, exact) <= 0.1
