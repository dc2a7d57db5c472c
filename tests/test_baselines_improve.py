"""Every method's improvement stage end to end on CPU (tiny preset, point_mass): same budget, same
evaluation, finite metrics; seed sweeps by vmap; budget errors."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from trees import trees_differ as _changed

from utility_jax.agents.train import SAC, SACConfig
from utility_jax.baselines import (
    BudgetConfig,
    RICEHParams,
    improve_with,
    make_improver,
    method_config,
    method_names,
)
from utility_jax.envs import make_env
from utility_jax.errors import BudgetError

ENV = make_env("point_mass", delay=5, episode_length=20)
AGENT_CFG = SACConfig(num_envs=4, batch_size=32, grad_updates_per_step=1, buffer_size=2048,
                      learning_starts=64, total_env_steps=64 + 4 * 20 * 3, steps_per_chunk=20,
                      eval_episodes=4, hidden=(32, 32))
BUDGET = BudgetConfig(env_steps=4 * 20 * 2, sac=AGENT_CFG)
METHOD_HP = {"rice": RICEHParams(reset_prob=1.0)}  # every episode after the first restarts
_RUNS: dict = {}


@pytest.fixture(scope="module")
def agent():
    ts, _ = jax.jit(SAC(AGENT_CFG, ENV).train)(jax.random.PRNGKey(0))
    return ts


def _run(method, agent_state, key=1):
    if (method, key) not in _RUNS:
        f = jax.jit(lambda s, k: improve_with(method, s, ENV, BUDGET, k,
                                              method_cfg=method_config(method, "tiny"),
                                              method_hp=METHOD_HP.get(method)))
        _RUNS[method, key] = jax.device_get(f(agent_state, jax.random.PRNGKey(key)))
    return _RUNS[method, key]


@pytest.mark.parametrize("method", method_names())
def test_improvement_stage_runs_with_the_common_budget_and_evaluation(agent, method):
    st, m = _run(method, agent)
    for path, v in jax.tree_util.tree_leaves_with_path(m):
        assert np.all(np.isfinite(np.asarray(v))), f"{method}: non-finite {path}"
    ch = m["chunks"]
    np.testing.assert_array_equal(ch["env_steps"], [80, 160])
    assert int(m["final"]["env_steps"]) == BUDGET.env_steps
    assert int(st.ts.env_steps) == int(agent.env_steps) + BUDGET.env_steps
    assert int(st.ts.buffer.size) == min(int(agent.buffer.size) + BUDGET.env_steps,
                                         st.ts.buffer.capacity)  # the agent's buffer, continued
    assert _changed(st.ts.params.actor, jax.device_get(agent.params.actor))
    # The same evaluation protocol: the agent's start evaluation is identical for every method.
    start = _run("continued", agent)[1]["start"]
    np.testing.assert_array_equal(m["start"]["eval_return"], start["eval_return"])

    if method == "rice":
        mask_cfg = method_config("rice", "tiny")
        assert int(m["final"]["explain_env_steps"]) == (mask_cfg.mask.env_steps
                                                        + mask_cfg.pool_size * 20)
        starts = ch["critical_starts"].sum() * AGENT_CFG.steps_per_chunk
        ends = ch["episode_ends"].sum() * AGENT_CFG.steps_per_chunk
        assert ends >= 4 and starts == ends  # reset_prob = 1: every new episode is a critical one
        assert ch["rnd_raw_bonus"].min() > 0
        assert m["explain"]["mask_training"]["blind_rate"].shape == (2,)
    else:
        assert int(m["final"]["explain_env_steps"]) == 0
    if method == "sil":
        assert ch["sil_buffer_size"][-1] > 0 and np.abs(ch["sil_actor_loss"]).sum() > 0
    if method == "lir":
        assert ch["r_in_std"][-1] > 0 and ch["meta_grad_norm"].min() > 0


def test_seed_sweep_by_vmap_matches_single_runs(agent):
    keys = jnp.stack([jax.random.PRNGKey(1), jax.random.PRNGKey(2)])
    agents = jax.tree.map(lambda x: jnp.stack([x, x]), agent)
    f = jax.jit(jax.vmap(lambda s, k: improve_with("sil", s, ENV, BUDGET, k,
                                                   method_cfg=method_config("sil", "tiny"))))
    _, m = jax.device_get(f(agents, keys))
    single = _run("sil", agent, key=1)[1]
    np.testing.assert_allclose(m["chunks"]["eval_return"][0], single["chunks"]["eval_return"],
                               rtol=1e-4, atol=1e-3)
    assert not np.array_equal(m["chunks"]["eval_return"][0], m["chunks"]["eval_return"][1])


def test_budget_and_method_errors():
    with pytest.raises(BudgetError, match="env_steps=80"):
        BudgetConfig(env_steps=100, sac=AGENT_CFG).validate()
    with pytest.raises(ValueError, match="unknown improvement method"):
        make_improver("nope", ENV, BUDGET)
    assert make_improver("sac", ENV, BUDGET).name == "continued"
