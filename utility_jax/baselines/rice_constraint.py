"""RICE + constraint (paper Table 3): UTILITY's constraint-only improvement with the constraint
built from RICE's critical states instead of UTILITY's misleading pairs.

The improvement method is held fixed (``Improver`` with ``variant="constraint_only"``, starting
from pi_hat, as UTILITY's constraint-only ablation does); only the low-level explanation changes:

1. RICE explains the agent (mask network, then the critical state of ``pool_size`` fresh
   trajectories, each with the agent's action there): ``rice_explain`` / ``critical_pairs``;
2. the cost c is ``explain.cost.make_cost`` on those pairs, with the normalisation and bandwidth
   taken from fresh demonstrations of the agent (the same estimator UTILITY's cost uses);
3. the budget is ``b = budget_fraction * J_c(demonstrations)`` under that cost, as for UTILITY.

Everything is a pure function of arrays (jit and vmap over seeds).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from utility_jax.agents.sac import SACNets, policy_sample
from utility_jax.baselines.rice import RICEConfig, RICEHParams, critical_pairs, rice_explain
from utility_jax.explain.cost import CostConfig, CostHParams, cost_return, make_cost
from utility_jax.explain.demos import collect_demos


def rice_cost(env, sac_nets: SACNets, agent_actor: Any, key: jax.Array, *, num_demos: int,
              discount: float, rice_cfg: RICEConfig = RICEConfig(),
              rice_hp: RICEHParams = RICEHParams(), cost_cfg: CostConfig = CostConfig(),
              cost_hp: CostHParams = CostHParams(), ref_policy=None):
    """The cost of RICE's critical pairs and its demonstrations' J_c.

    Returns ``(CostParams, J_c, diagnostics dict)``: J_c of num_demos fresh agent
    demonstrations, or, with ``ref_policy(obs, key) -> action`` (e.g. pi_hat, where the
    improvement starts), of num_demos fresh episodes of that policy. The cost's K is RICE's
    ``pool_size``.
    """
    k_rice, k_demo = jax.random.split(key)
    expl = rice_explain(env, sac_nets, agent_actor, k_rice, rice_cfg, rice_hp)
    obs, action = critical_pairs(expl.pool)
    policy = lambda o, k: policy_sample(sac_nets, agent_actor, o, k)[0]
    demos = collect_demos(env, policy, k_demo, num_demos, keep_states=False)
    flat_obs = demos.obs.reshape((-1, demos.obs.shape[-1]))
    flat_act = demos.action.reshape((-1, demos.action.shape[-1]))
    flat_valid = demos.valid.reshape(-1).astype(jnp.float32)
    ok = jnp.ones((obs.shape[0],), jnp.float32)
    cost = make_cost(obs, action, ok, flat_obs, flat_act, flat_valid, cost_cfg, cost_hp)
    if ref_policy is not None:
        demos = collect_demos(env, ref_policy, jax.random.fold_in(k_demo, 1), num_demos,
                              keep_states=False)
    jc = cost_return(cost, demos.obs, demos.action, demos.step, discount, demos.valid)
    diag = {"rice_mask_fidelity": expl.metrics["fidelity"], "critical_pairs": obs.shape[0]}
    return cost, jc, diag
