"""The zero-action reference policy: each base agent's own evaluation, on its actor with zeroed
policy parameters, scores exactly the policy a = 0 (utility_jax.agents.algos.zero_action_actor)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from utility_jax.agents.algos import actor_params, default_hparams, make_agent, zero_action_actor
from utility_jax.agents.common import evaluate_policy
from utility_jax.envs import make_env
from utility_jax.presets import agent_preset


@pytest.mark.parametrize("algo", ["sac", "ppo", "td3"])
def test_zeroed_actor_evaluates_the_zero_action_policy(algo):
    env = make_env("point_mass", delay=0, episode_length=12)
    agent = make_agent(algo, env, agent_preset(algo, "tiny"))
    ts = agent.init(jax.random.PRNGKey(0), default_hparams(agent))
    actor = actor_params(agent, ts)
    key = jax.random.PRNGKey(3)
    got = jax.jit(agent.evaluate)(zero_action_actor(agent, actor), key)
    want = evaluate_policy(env, lambda o: jnp.zeros((o.shape[0], env.action_size)), key,
                           agent.cfg.eval_episodes)
    for k in ("eval_return", "eval_return_std", "eval_length"):
        np.testing.assert_allclose(got[k], want[k], rtol=1e-6, err_msg=k)
    # ...and differs from the agent's own (random-init) policy, so the check can fail.
    assert float(jax.jit(agent.evaluate)(actor, key)["eval_return"]) != float(want["eval_return"])
