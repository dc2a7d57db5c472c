"""ML-IRL: the reward gradient, its link to the likelihood, rescaling, and the iteration loop."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from utility_jax.agents.sac import SACHParams
from utility_jax.agents.train import SACConfig
from utility_jax.envs import make_env
from utility_jax.explain.demos import collect_demos
from utility_jax.explain.irl import (
    MLIRL,
    IRLConfig,
    IRLHParams,
    RewardNet,
    RewardParams,
    alive_fraction,
    apply_reward,
    fit_reward_scale,
    reward_objective,
)


def _flat(tree):
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    sizes = [x.size for x in leaves]
    vec = jnp.concatenate([x.reshape(-1) for x in leaves])

    def unflat(v):
        out, i = [], 0
        for x, n in zip(leaves, sizes, strict=True):
            out.append(v[i:i + n].reshape(x.shape))
            i += n
        return jax.tree_util.tree_unflatten(treedef, out)

    return vec, unflat


def test_reward_gradient_matches_finite_differences():
    with jax.enable_x64(True):
        net = RewardNet((8, 8), clip=3.0)
        k = jax.random.split(jax.random.PRNGKey(0), 6)
        d_obs, d_act = jax.random.normal(k[0], (5, 3)), jax.random.uniform(k[1], (5, 2), minval=-1)
        p_obs, p_act = jax.random.normal(k[2], (7, 3)), jax.random.uniform(k[3], (7, 2), minval=-1)
        d_w = jnp.array([1.0, 1.0, 0.0, 1.0, 1.0])  # one invalid demonstrated step
        p_w = jnp.ones(7)
        params = jax.tree_util.tree_map(lambda x: x.astype(jnp.float64) * 3.0,
                                        net.init(k[4], d_obs, d_act))
        rp = RewardParams(params, jnp.zeros(3), jnp.ones(3))
        vec, unflat = _flat(params)

        @jax.jit
        def J(v):
            return reward_objective(net, rp._replace(net=unflat(v)), d_obs, d_act, d_w, p_obs,
                                    p_act, p_w)

        g = jax.jit(jax.grad(J))(vec)
        # The gradient is E_D[grad r_hat] - E_pi[grad r_hat], computed independently here.
        gr = jax.jit(jax.jacobian(
            lambda v, o, a: apply_reward(net, rp._replace(net=unflat(v)), o, a)))
        want = (gr(vec, d_obs, d_act) * d_w[:, None]).sum(0) / d_w.sum() - gr(vec, p_obs, p_act).mean(0)
        np.testing.assert_allclose(np.asarray(g), np.asarray(want), rtol=1e-9, atol=1e-12)
        for i in range(5):
            u = jax.random.normal(jax.random.PRNGKey(10 + i), vec.shape)
            eps = 1e-6
            fd = (J(vec + eps * u) - J(vec - eps * u)) / (2 * eps)
            np.testing.assert_allclose(float(g @ u), float(fd), rtol=1e-6, atol=1e-9)
        # The output clip is active on this batch (so the test covers it): |r_hat| < clip.
        r = apply_reward(net, rp, d_obs, d_act)
        assert float(jnp.max(jnp.abs(r))) < 3.0


def test_ml_irl_gradient_is_the_log_likelihood_gradient_on_a_one_step_task():
    # One step then termination, alpha = 1: the soft-optimal policy of r_hat is
    # pi(a) = exp(r_hat(a)) / Z on [-1, 1], so the log-likelihood of D is
    # L = mean_D r_hat(a_i) - log Z, whose gradient ML-IRL estimates by E_D - E_pi.
    with jax.enable_x64(True):
        net = RewardNet((16,), clip=10.0)
        obs1 = jnp.ones((1, 2))
        d_act = jnp.array([[0.3], [0.5], [0.45], [-0.2]])
        d_obs = jnp.repeat(obs1, 4, 0)
        grid = jnp.linspace(-1.0, 1.0, 4001)[:, None]
        g_obs = jnp.repeat(obs1, grid.shape[0], 0)
        params = jax.tree_util.tree_map(lambda x: x.astype(jnp.float64) * 2.0,
                                        net.init(jax.random.PRNGKey(0), d_obs, d_act))
        rp = RewardParams(params, jnp.zeros(2), jnp.ones(2))
        vec, unflat = _flat(params)
        da = 2.0 / (grid.shape[0] - 1)
        trap = jnp.ones(grid.shape[0]).at[0].set(0.5).at[-1].set(0.5) * da

        @jax.jit
        def loglik(v):
            r_d = apply_reward(net, rp._replace(net=unflat(v)), d_obs, d_act)
            r_g = apply_reward(net, rp._replace(net=unflat(v)), g_obs, grid)
            return r_d.mean() - jnp.log(jnp.sum(trap * jnp.exp(r_g)))

        def ml_irl_objective(v):
            r_g = apply_reward(net, rp._replace(net=unflat(vec)), g_obs, grid)
            w = jax.lax.stop_gradient(trap * jnp.exp(r_g))  # samples of pi as quadrature weights
            return reward_objective(net, rp._replace(net=unflat(v)), d_obs, d_act, jnp.ones(4),
                                    g_obs, grid, w)

        g = jax.jit(jax.grad(ml_irl_objective))(vec)
        for i in range(4):
            u = jax.random.normal(jax.random.PRNGKey(i), vec.shape)
            eps = 1e-5
            fd = (loglik(vec + eps * u) - loglik(vec - eps * u)) / (2 * eps)
            np.testing.assert_allclose(float(g @ u), float(fd), rtol=1e-5, atol=1e-8)


def test_episode_objective_is_the_log_likelihood_gradient_where_episodes_terminate():
    # Two steps at most, alpha = 1, deterministic dynamics: in s0 an action a < 0 ends the episode
    # (absorbing, zero reward), a >= 0 leads to s1 and one more action b. The soft-optimal policy
    # gives a trajectory the probability exp(sum_t r_hat) / Z, Z = int_a exp(r_hat(s0, a)
    # + [a >= 0] V(s1)) with V(s1) = log int_b exp(r_hat(s1, b)), so grad log-likelihood of D is
    # E_D[sum_t grad r_hat] - E_pi[sum_t grad r_hat]: the "episode" objective times T = 2. The
    # per-step means ("step") miss it where the two sides' episodes differ in length.
    with jax.enable_x64(True):
        net = RewardNet((16,), clip=10.0)
        s0, s1 = jnp.array([1.0, 0.0]), jnp.array([0.0, 1.0])
        grid = jnp.linspace(-1.0, 1.0, 4001)[:, None]
        da = 2.0 / (grid.shape[0] - 1)
        trap = jnp.ones(grid.shape[0]).at[0].set(0.5).at[-1].set(0.5) * da
        # D: three demonstrations, one of which falls at once (its second step is invalid).
        a_d, b_d = jnp.array([0.4, -0.3, 0.7]), jnp.array([0.1, 0.0, -0.5])
        d_obs = jnp.concatenate([jnp.repeat(s0[None], 3, 0), jnp.repeat(s1[None], 3, 0)])
        d_act = jnp.concatenate([a_d, b_d])[:, None]
        d_w = jnp.concatenate([jnp.ones(3), (a_d >= 0).astype(jnp.float64)])
        g0, g1 = jnp.repeat(s0[None], grid.shape[0], 0), jnp.repeat(s1[None], grid.shape[0], 0)
        params = jax.tree_util.tree_map(lambda x: x.astype(jnp.float64) * 2.0,
                                        net.init(jax.random.PRNGKey(0), d_obs, d_act))
        rp = RewardParams(params, jnp.zeros(2), jnp.ones(2))
        vec, unflat = _flat(params)
        go = (grid[:, 0] >= 0).astype(jnp.float64)

        def r(v, obs, act):
            return apply_reward(net, rp._replace(net=unflat(v)), obs, act)

        @jax.jit
        def loglik(v):
            v1 = jnp.log(jnp.sum(trap * jnp.exp(r(v, g1, grid))))
            log_z = jnp.log(jnp.sum(trap * jnp.exp(r(v, g0, grid) + go * v1)))
            return jnp.sum(d_w * r(v, d_obs, d_act)) / 3 - log_z

        # pi_hat's state-action distribution as quadrature weights: a in s0 (mass 1), then b in
        # s1 with the probability of reaching it.
        v1 = jnp.log(jnp.sum(trap * jnp.exp(r(vec, g1, grid))))
        pa = trap * jnp.exp(r(vec, g0, grid) + go * v1)
        pa = pa / pa.sum()
        pb = trap * jnp.exp(r(vec, g1, grid) - v1) * jnp.sum(pa * go)
        p_obs, p_act = jnp.concatenate([g0, g1]), jnp.concatenate([grid, grid])
        p_w = jax.lax.stop_gradient(jnp.concatenate([pa, pb]))
        # pi_hat's episodes are longer than D's: (1 + P(a >= 0)) / 2 against 5 / 6 of T.
        assert float((1 + jnp.sum(pa * go)) / 2) - 5 / 6 > 0.1

        def objective(v, norms):
            return reward_objective(net, rp._replace(net=unflat(v)), d_obs, d_act, d_w, p_obs,
                                    p_act, p_w, *norms)

        T = 2.0
        g_ep = jax.jit(jax.grad(lambda v: T * objective(v, (3 * T, 1 * T))))(vec)
        g_step = jax.jit(jax.grad(lambda v: objective(v, (None, None))))(vec)
        for i in range(4):
            u = jax.random.normal(jax.random.PRNGKey(i), vec.shape)
            eps = 1e-6  # exp(r_hat) is steep here: 1e-5 leaves a 1e-5 relative error
            fd = (loglik(vec + eps * u) - loglik(vec - eps * u)) / (2 * eps)
            np.testing.assert_allclose(float(g_ep @ u), float(fd), rtol=1e-6, atol=1e-8)
            assert abs(float(g_step @ u) * T - float(fd)) > 1e-3 * (1 + abs(float(fd)))


class _ConstantNet:
    """A reward 'network' whose output is r(s, a) = obs[0] + c: the objective's response to r's
    level."""

    def apply(self, c, z, action):
        return z[..., 0] + c


def test_episode_objective_gives_a_constant_the_difference_of_the_episode_lengths():
    """Adding c to r_hat moves the per-step objective by nothing and the per-episode one by c
    times (D's mean episode length - pi_hat's) / T; for buffer rows pi_hat's length comes from
    ``alive_fraction``: the mean last finished episode of the envs that have finished one."""
    net = _ConstantNet()
    d_obs, d_w = jnp.arange(8.0)[:, None], jnp.array([1, 1, 1, 1, 1, 1, 0, 0], jnp.float32)
    p_obs, p_w = jnp.arange(6.0)[:, None] - 2.0, jnp.ones(6)
    rp = RewardParams(0.0, jnp.zeros(1), jnp.ones(1))
    act = jnp.zeros((8, 1))
    # D: 2 episodes of T = 4 slots, 6 valid steps; pi: 6 buffer rows whose episodes last 2 steps.
    env_state = type("S", (), {"info": {"episodes_done": jnp.array([0, 3, 1]),
                                        "last_length": jnp.array([0, 2, 2])}})()
    alive = alive_fraction(env_state, 4)
    np.testing.assert_allclose(float(alive), 0.5)
    norms = (2 * 4.0, float(jnp.sum(p_w)) / alive)

    def J(c, *n):
        return float(reward_objective(net, rp._replace(net=c), d_obs, act, d_w, p_obs,
                                      act[:6], p_w, *n))

    np.testing.assert_allclose(J(1.5) - J(0.0), 0.0, atol=1e-6)
    np.testing.assert_allclose(J(1.5, *norms) - J(0.0, *norms), 1.5 * (6 / 8 - 0.5), rtol=1e-6)
    none = type("S", (), {"info": {"episodes_done": jnp.zeros(3, jnp.int32),
                                   "last_length": jnp.zeros(3, jnp.int32)}})()
    assert float(alive_fraction(none, 4)) == 1.0  # no episode finished yet


def test_episode_objective_equals_the_step_one_without_terminations():
    """On point_mass (no termination) both normalisations take the same reward step, bit for
    bit, from the buffer and from rollouts; an unknown one is refused."""
    env = make_env("point_mass", delay=5, episode_length=10)
    pol = lambda o, k: jnp.clip(o[:, 2:] / 0.2, -1.0, 1.0)
    demos = jax.jit(lambda k: collect_demos(env, pol, k, 4))(jax.random.PRNGKey(0))
    assert float(jnp.min(demos.valid)) == 1.0
    hp = IRLHParams(reward_lr=1e-2)
    for mode in ("buffer", "rollouts"):
        got = {}
        for objective in ("step", "episode"):
            irl = _tiny_irl(env, policy_samples=mode, objective=objective)
            st = jax.jit(irl.init)(jax.random.PRNGKey(1), demos, hp)
            st, m = jax.jit(irl.iteration)(st, demos, hp)
            got[objective] = jax.tree_util.tree_leaves(st.reward_params)
            assert float(m["pi_hat_alive_fraction"]) == 1.0 == float(m["demo_alive_fraction"])
        for a, b in zip(got["step"], got["episode"], strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    with pytest.raises(ValueError, match="objective must be 'step' or 'episode'"):
        _tiny_irl(env, objective="trajectory").cfg.validate()


def test_rescaling_rules():
    k1, k2 = jax.random.split(jax.random.PRNGKey(0))
    r = jax.random.normal(k1, (6, 20)) * 2.0 - 1.0
    r_hat = 0.1 * r + 5.0 + 0.05 * jax.random.normal(k2, (6, 20))
    valid = jnp.ones((6, 20)).at[0, 15:].set(0.0)
    sc = fit_reward_scale(r_hat, r, valid, "step")
    scaled = sc.scale * r_hat + sc.shift
    v = np.asarray(valid) > 0
    np.testing.assert_allclose(np.asarray(scaled)[v].mean(), np.asarray(r)[v].mean(), atol=1e-4)
    np.testing.assert_allclose(np.asarray(scaled)[v].std(), np.asarray(r)[v].std(), rtol=1e-4)
    assert float(sc.scale) > 0
    # "return": per-trajectory returns of the scaled r_hat match those of r in mean and std.
    sc = fit_reward_scale(r_hat, r, jnp.ones((6, 20)), "return")
    R = np.asarray(r).sum(1)
    Rh = np.asarray(sc.scale * r_hat + sc.shift).sum(1)
    np.testing.assert_allclose([Rh.mean(), Rh.std()], [R.mean(), R.std()], rtol=1e-4)
    # A constant r_hat maps to the constant mean of r (no division by zero).
    sc = fit_reward_scale(jnp.full((6, 20), 3.0), r, valid, "return")
    np.testing.assert_allclose(np.asarray(sc.scale * 3.0 + sc.shift),
                               np.asarray(r)[v].mean(), atol=1e-5)
    with pytest.raises(ValueError):
        fit_reward_scale(r_hat, r, valid, "minmax")


def _tiny_irl(env, iters=3, **kw):
    sac = SACConfig(num_envs=4, batch_size=32, grad_updates_per_step=1, buffer_size=2048,
                    learning_starts=32, total_env_steps=32 + 4 * 10 * iters, steps_per_chunk=10,
                    eval_episodes=4, hidden=(16, 16))
    return MLIRL(IRLConfig(sac=sac, reward_hidden=(16,), policy_episodes=4, **kw), env)


def test_ml_irl_iterations_compile_once_and_move_the_reward():
    env = make_env("point_mass", delay=5, episode_length=10)
    pol = lambda o, k: jnp.clip(o[:, 2:] / 0.2, -1.0, 1.0)
    demos = jax.jit(lambda k: collect_demos(env, pol, k, 4))(jax.random.PRNGKey(0))
    irl = _tiny_irl(env, bc_steps=20)
    hp = IRLHParams(reward_lr=1e-2)
    st = jax.jit(irl.init)(jax.random.PRNGKey(1), demos, hp)
    r0 = apply_reward(irl.net, st.reward_params, demos.obs, demos.action)
    traces = []

    def it(s, d, h):
        traces.append(1)
        return irl.iteration(s, d, h)

    step = jax.jit(it, donate_argnums=(0,))
    js = []
    for _ in range(irl.num_iterations):
        st, m = step(st, demos, hp)
        js.append(float(m["irl_objective"]))
    assert len(traces) == 1
    assert int(st.iteration) == 3 and all(np.isfinite(js))
    r1 = apply_reward(irl.net, st.reward_params, demos.obs, demos.action)
    assert not np.allclose(np.asarray(r0), np.asarray(r1))
    im = jax.jit(irl.imitation_metrics)(st, demos, jax.random.PRNGKey(2))
    for k in ("agent_return", "pi_hat_return", "log_likelihood", "action_error", "return_gap"):
        assert np.isfinite(float(im[k])), k
    np.testing.assert_allclose(float(im["log_likelihood_uniform"]), -2 * np.log(2.0), rtol=1e-6)
    # The default temperature is ML-IRL's fixed alpha = 1 (IRLHParams.sac): it does not move.
    np.testing.assert_allclose(float(jnp.exp(st.sac.params.log_alpha)), 1.0, rtol=1e-6)


def test_reward_init_scale_zero_starts_r_hat_at_zero_and_the_reward_step_moves_it():
    """IRLHParams.reward_init_scale multiplies the output layer's initial kernel: 1 is flax's
    init, bit for bit; 0 gives r_hat = 0 on every pair (so J = 0 before the first reward step)
    and the first iteration's reward step still moves it (the output kernel's gradient is the
    last hidden layer's activations, not 0)."""
    env = make_env("point_mass", delay=5, episode_length=10)
    pol = lambda o, k: jnp.clip(o[:, 2:] / 0.2, -1.0, 1.0)
    demos = jax.jit(lambda k: collect_demos(env, pol, k, 4))(jax.random.PRNGKey(0))
    irl = _tiny_irl(env)
    key = jax.random.PRNGKey(1)
    one = jax.jit(irl.init)(key, demos, IRLHParams(reward_lr=1e-2))
    half = jax.jit(irl.init)(key, demos, IRLHParams(reward_lr=1e-2, reward_init_scale=0.5))
    zero_hp = IRLHParams(reward_lr=1e-2, reward_init_scale=0.0)
    zero = jax.jit(irl.init)(key, demos, zero_hp)
    net = irl.net.init(jax.random.split(key, 4)[1], demos.obs[0, :1], demos.action[0, :1])
    for a, b in zip(jax.tree_util.tree_leaves(one.reward_params.net),
                    jax.tree_util.tree_leaves(net), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    r1, r_half = (apply_reward(irl.net, s.reward_params, demos.obs, demos.action)
                  for s in (one, half))
    assert float(jnp.std(r1)) > 1e-3
    # tanh clip: r = clip tanh(raw / clip); halving the raw output halves r to first order.
    np.testing.assert_allclose(np.asarray(r_half), 0.5 * np.asarray(r1), rtol=0.05, atol=1e-4)
    obs = jax.random.normal(jax.random.PRNGKey(5), (64, env.observation_size)) * 3.0
    act = jax.random.uniform(jax.random.PRNGKey(6), (64, env.action_size), minval=-1, maxval=1)
    np.testing.assert_array_equal(np.asarray(apply_reward(irl.net, zero.reward_params, obs,
                                                          act)), 0.0)
    st, m = jax.jit(irl.iteration)(zero, demos, zero_hp)
    r_after = apply_reward(irl.net, st.reward_params, demos.obs, demos.action)
    assert float(jnp.std(r_after)) > 0.0 and np.isfinite(float(m["irl_objective"]))


def test_policy_samples_auto_uses_the_buffer_only_while_its_rows_are_recent():
    """``policy_samples="auto"``: the learner's buffer while D's horizon T spans at most two
    iterations (T <= 2 * steps_per_chunk, here 20), fresh rollouts beyond, where the iteration is
    the explicit ``"rollouts"`` one; the explicit modes are kept whatever T."""
    env = make_env("point_mass", delay=5, episode_length=30)
    assert [_tiny_irl(env).samples_mode(t) for t in (10, 20, 21, 1000)] == [
        "buffer", "buffer", "rollouts", "rollouts"]
    assert _tiny_irl(env, policy_samples="buffer").samples_mode(1000) == "buffer"
    assert _tiny_irl(env, policy_samples="rollouts").samples_mode(10) == "rollouts"
    with pytest.raises(ValueError, match="policy_samples must be 'auto', 'buffer' or"):
        _tiny_irl(env, policy_samples="recent").cfg.validate()
    pol = lambda o, k: jnp.clip(o[:, 2:] / 0.2, -1.0, 1.0)
    demos = jax.jit(lambda k: collect_demos(env, pol, k, 4))(jax.random.PRNGKey(0))
    hp = IRLHParams(reward_lr=1e-2)
    got = {}
    for mode in ("auto", "rollouts", "buffer"):
        irl = _tiny_irl(env, policy_samples=mode)
        st = jax.jit(irl.init)(jax.random.PRNGKey(1), demos, hp)
        st, m = jax.jit(irl.iteration)(st, demos, hp)
        got[mode] = [np.asarray(x) for x in jax.tree_util.tree_leaves(
            (st.reward_params, m["pi_hat_return_stochastic"]))]
    for a, b in zip(got["auto"], got["rollouts"], strict=True):
        np.testing.assert_array_equal(a, b)
    assert any(not np.array_equal(a, b) for a, b in zip(got["auto"], got["buffer"], strict=True))


@pytest.mark.slow
def test_ml_irl_imitates_a_goal_reaching_agent_on_point_mass():
    # The agent heads straight for the goal (return about -2 at T=25; random is about -25).
    T = 25
    env = make_env("point_mass", delay=5, episode_length=T)
    pol = lambda o, k: jnp.clip(o[:, 2:] / 0.2, -1.0, 1.0)
    demos = jax.jit(lambda k: collect_demos(env, pol, k, 10))(jax.random.PRNGKey(0))
    sac = SACConfig(num_envs=8, batch_size=128, grad_updates_per_step=2, buffer_size=20_000,
                    learning_starts=64, total_env_steps=64 + 8 * 50 * 40, steps_per_chunk=50,
                    eval_episodes=16, hidden=(64, 64), target_entropy=-4.0)
    irl = MLIRL(IRLConfig(sac=sac, reward_hidden=(32, 32), policy_episodes=16), env)
    hp = IRLHParams(sac=SACHParams(actor_lr=1e-3, critic_lr=1e-3, init_alpha=0.1, alpha_lr=1e-3))
    st, m = jax.jit(irl.train)(jax.random.PRNGKey(1), demos, hp)
    im = jax.jit(irl.imitation_metrics)(st, demos, jax.random.PRNGKey(2))
    assert float(im["pi_hat_return"]) > -5.0, im
    assert float(im["action_error"]) < 0.8 * float(im["action_error_zero"]), im
