"""The two-level explanation of a non-optimal agent (paper section 3, appendix B; DESIGN.md section 4).

* ``demos``: roll out the black-box agent for m trajectories (with env-state snapshots);
* ``irl``: high level, ML-IRL's reward r_hat and soft policy pi_hat on the SAC core, rescaling;
* ``mc_q``: Monte-Carlo Q^{pi_hat}_r from restored env states and its regression Q_omega;
* ``misleading``: the misleading level l(s, a) over D and the top-K set C;
* ``cost``: the cost c(s, a) on C and the estimator of J_c(pi);
* ``report``: explanation.json, pictures and a viewer;
* ``stage``: ``run_explanation(env, policy, cfg, out_dir, key) -> Explanation`` and
  ``run_explanation_batched`` (S agents at once, vmapped over the seeds).

See docs/explain.md.
"""

from utility_jax.explain.cost import (
    CostConfig,
    CostHParams,
    CostParams,
    cost_fn,
    cost_return,
    kernel_max,
    make_cost,
    neighbour_distance,
)
from utility_jax.explain.demos import (
    Demos,
    Policy,
    PolicyFn,
    black_box,
    collect_demos,
    flatten_pairs,
    sac_policy_fn,
)
from utility_jax.explain.irl import (
    MLIRL,
    IRLConfig,
    IRLHParams,
    IRLState,
    RewardNet,
    RewardParams,
    RewardScale,
    alive_fraction,
    apply_reward,
    behaviour_cloning,
    fit_reward_scale,
    reward_objective,
    scaled_reward,
    scaled_reward_fn,
)
from utility_jax.explain.mc_q import (
    MCQConfig,
    MCQHParams,
    QNet,
    QParams,
    RegressionSet,
    build_regression_set,
    fidelity_check,
    fit_q,
    mc_returns,
    q_features,
    r_squared,
)
from utility_jax.explain.misleading import (
    MisleadingConfig,
    MisleadingHParams,
    MisleadingLevels,
    MisleadingPairs,
    misleading_level,
    top_k_pairs,
)
from utility_jax.explain.stage import (
    ExplainConfig,
    ExplainHParams,
    Explanation,
    explain_preset,
    explanation_template,
    load_explanation,
    run_explanation,
    run_explanation_batched,
    save_explanation,
)

__all__ = [
    "CostConfig",
    "CostHParams",
    "CostParams",
    "Demos",
    "ExplainConfig",
    "ExplainHParams",
    "Explanation",
    "IRLConfig",
    "IRLHParams",
    "IRLState",
    "MCQConfig",
    "MCQHParams",
    "MLIRL",
    "MisleadingConfig",
    "MisleadingHParams",
    "MisleadingLevels",
    "MisleadingPairs",
    "Policy",
    "PolicyFn",
    "QNet",
    "QParams",
    "RegressionSet",
    "RewardNet",
    "RewardParams",
    "RewardScale",
    "alive_fraction",
    "apply_reward",
    "behaviour_cloning",
    "black_box",
    "build_regression_set",
    "collect_demos",
    "cost_fn",
    "cost_return",
    "explain_preset",
    "explanation_template",
    "fidelity_check",
    "fit_q",
    "fit_reward_scale",
    "flatten_pairs",
    "kernel_max",
    "load_explanation",
    "make_cost",
    "mc_returns",
    "misleading_level",
    "neighbour_distance",
    "q_features",
    "r_squared",
    "reward_objective",
    "run_explanation",
    "run_explanation_batched",
    "sac_policy_fn",
    "save_explanation",
    "scaled_reward",
    "scaled_reward_fn",
    "top_k_pairs",
]
