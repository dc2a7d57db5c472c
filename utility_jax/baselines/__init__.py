"""Baselines that fine-tune the agent with its own algorithm (SAC, TD3 or PPO), with the same
budget and evaluation as UTILITY.

* ``rice``: RICE (Cheng et al. 2024): mask-network explanation, critical-state pool, refinement
  from mixed initial states with an RND bonus; ``critical_pairs`` exports the critical states as
  state-action pairs for "RICE + constraint". SAC, TD3, PPO.
* ``sil``: self-imitation learning (Oh et al. 2018). SAC, TD3, PPO.
* ``lir``: learned intrinsic reward (Zheng et al. 2018), meta-gradient through one policy
  update. SAC, TD3, PPO.
* ``continued``: "<agent> continued", the agent's own algorithm on r from the agent (the
  control). SAC, TD3, PPO.
* ``improve_with(method, agent_state, env, budget_cfg, key)``: the common entry; the agent config
  in ``budget_cfg.sac`` selects the algorithm (``learners``: ``SACLearner``, ``TD3Learner``,
  ``PPOLearner``).

See ``docs/baselines.md``.
"""

from utility_jax.baselines.common import BudgetConfig, ImproveState
from utility_jax.baselines.continued import Continued
from utility_jax.baselines.improve import (
    ALIASES,
    METHOD_ALGOS,
    METHODS,
    improve_with,
    make_improver,
    method_names,
    supported_algos,
)
from utility_jax.baselines.learners import (
    PPOLearner,
    SACLearner,
    TD3Learner,
    algo_of,
    learner_for,
)
from utility_jax.baselines.lir import (
    LIR,
    IntrinsicReward,
    LIRConfig,
    LIRHParams,
    intrinsic_reward,
    lookahead_objective,
    meta_gradient,
    mixed_reward_fn,
    ppo_lookahead_objective,
    ppo_meta_gradient,
    td3_lookahead_objective,
    td3_meta_gradient,
)
from utility_jax.baselines.mask_net import (
    MaskConfig,
    MaskHParams,
    MaskParams,
    importance,
    mask_fidelity,
    masked_action,
    train_mask,
)
from utility_jax.baselines.presets import ALGO_PRESETS, METHOD_PRESETS, method_config
from utility_jax.baselines.rice import (
    RICE,
    CriticalPool,
    RICEConfig,
    RICEExplanation,
    RICEHParams,
    critical_pairs,
    critical_restarts,
    critical_rollout,
    restore_critical,
    rice_explain,
)
from utility_jax.baselines.rnd import (
    RNDConfig,
    RNDHParams,
    RNDState,
    bonus_reward_fn,
    normalised_bonus,
    raw_bonus,
    rnd_init,
    rnd_update,
)
from utility_jax.baselines.sil import (
    SIL,
    SILConfig,
    SILHParams,
    episode_returns,
    ppo_sil_losses,
    sil_losses,
    sil_terms,
    sil_value,
    td3_sil_losses,
    td3_sil_value,
)

__all__ = [
    "ALGO_PRESETS", "ALIASES", "BudgetConfig", "Continued", "CriticalPool", "ImproveState",
    "IntrinsicReward", "LIR", "LIRConfig", "LIRHParams", "METHODS", "METHOD_ALGOS",
    "METHOD_PRESETS", "MaskConfig", "MaskHParams", "MaskParams", "PPOLearner", "RICE",
    "RICEConfig", "RICEExplanation", "RICEHParams", "RNDConfig", "RNDHParams", "RNDState", "SIL",
    "SILConfig", "SILHParams", "SACLearner", "TD3Learner", "algo_of", "bonus_reward_fn",
    "critical_pairs", "critical_restarts", "critical_rollout", "episode_returns", "importance",
    "improve_with", "intrinsic_reward", "learner_for", "lookahead_objective", "make_improver",
    "mask_fidelity", "masked_action", "meta_gradient", "method_config", "method_names",
    "mixed_reward_fn", "normalised_bonus", "ppo_lookahead_objective", "ppo_meta_gradient",
    "ppo_sil_losses", "raw_bonus", "restore_critical", "rice_explain", "rnd_init", "rnd_update",
    "sil_losses", "sil_terms", "sil_value", "supported_algos", "td3_lookahead_objective",
    "td3_meta_gradient", "td3_sil_losses", "td3_sil_value", "train_mask",
]
