"""Which of the agent's policies the pipeline hands to the explanation (``demo_policy``), and
with which sweepable scalars (``irl_reward_lr``)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import utility_jax.explain as explain_mod
from utility_jax import pipeline
from utility_jax.agents.sac import SACHParams, policy_mode, policy_sample, sac_init
from utility_jax.agents.train import SAC, TrainState
from utility_jax.envs import make_env
from utility_jax.presets import AGENT_PRESETS, improve_preset


def _captured_policy(monkeypatch, tmp_path, demo_policy, seen=None, **options):
    """Run the pipeline's explanation step with the explanation itself stubbed out; return the
    black-box policy it was given, the agent and its (batched) actor parameters (and in
    ``seen`` what else it was given)."""
    env = make_env("point_mass", delay=5, episode_length=10)
    agent = SAC(AGENT_PRESETS["tiny"], env)
    params, _ = jax.vmap(lambda k: sac_init(agent.nets, k, env.observation_size, SACHParams()))(
        jax.random.split(jax.random.PRNGKey(3), 2))
    ts = TrainState(params, None, None, None, None, None, None)
    seen = {} if seen is None else seen

    def fake_batched(env_, act, actors, ecfg, outs, keys, hp):
        seen["act"], seen["actors"], seen["hp"] = act, actors, hp
        return [None] * len(outs)

    monkeypatch.setattr(explain_mod, "run_explanation_batched", fake_batched)
    cfg = pipeline.PipelineConfig(agent=agent.cfg, explain_preset="tiny",
                                  improve=improve_preset("tiny"), demo_policy=demo_policy,
                                  **options)
    pipeline._explain_all(env, cfg, tmp_path, ts, agent, seed=0, seeds=2, log=lambda *_: None)
    return seen["act"], agent, params.actor


def test_default_demonstrates_the_deterministic_policy(monkeypatch, tmp_path):
    assert pipeline.PipelineConfig.__dataclass_fields__["demo_policy"].default == "deterministic"
    act, agent, actors = _captured_policy(monkeypatch, tmp_path, "deterministic")
    obs = jax.random.normal(jax.random.PRNGKey(0), (5, agent.env.observation_size))
    actor0 = jax.tree_util.tree_map(lambda x: x[0], actors)
    a1 = act(actor0, obs, jax.random.PRNGKey(1))
    a2 = act(actor0, obs, jax.random.PRNGKey(2))
    np.testing.assert_array_equal(a1, a2)  # no sampling
    np.testing.assert_allclose(a1, policy_mode(agent.nets, actor0, obs), rtol=1e-6)


def test_stochastic_demo_policy_samples_the_agents_tanh_gaussian(monkeypatch, tmp_path):
    act, agent, actors = _captured_policy(monkeypatch, tmp_path, "stochastic")
    obs = jax.random.normal(jax.random.PRNGKey(0), (5, agent.env.observation_size))
    actor1 = jax.tree_util.tree_map(lambda x: x[1], actors)
    key = jax.random.PRNGKey(4)
    a = act(actor1, obs, key)
    np.testing.assert_allclose(a, policy_sample(agent.nets, actor1, obs, key)[0], rtol=1e-6)
    assert float(jnp.max(jnp.abs(a - act(actor1, obs, jax.random.PRNGKey(5))))) > 1e-3


def test_unknown_demo_policy_is_refused(monkeypatch, tmp_path):
    with pytest.raises(ValueError, match="deterministic, stochastic"):
        _captured_policy(monkeypatch, tmp_path, "greedy")


def test_irl_reward_lr_reaches_the_explanation_and_nothing_else_changes(monkeypatch, tmp_path):
    from utility_jax.explain import ExplainHParams

    default, set_lr = {}, {}
    _captured_policy(monkeypatch, tmp_path / "a", "deterministic", default)
    _captured_policy(monkeypatch, tmp_path / "b", "deterministic", set_lr, irl_reward_lr=1e-4)
    assert default["hp"] == ExplainHParams()
    assert set_lr["hp"].irl.reward_lr == 1e-4 != ExplainHParams().irl.reward_lr
    assert set_lr["hp"]._replace(irl=set_lr["hp"].irl._replace(
        reward_lr=ExplainHParams().irl.reward_lr)) == ExplainHParams()


def test_irl_reward_init_scale_reaches_the_explanation_and_nothing_else_changes(monkeypatch,
                                                                                tmp_path):
    from utility_jax.explain import ExplainHParams

    seen = {}
    _captured_policy(monkeypatch, tmp_path, "deterministic", seen, irl_reward_init_scale=0.0)
    assert seen["hp"].irl.reward_init_scale == 0.0 != ExplainHParams().irl.reward_init_scale
    assert seen["hp"]._replace(irl=seen["hp"].irl._replace(
        reward_init_scale=ExplainHParams().irl.reward_init_scale)) == ExplainHParams()
