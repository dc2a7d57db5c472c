"""Named method configurations matching the agent presets of ``utility_jax.presets``:
``tiny`` (tests, seconds on CPU), ``cpu`` (minutes on 2 cores), ``gpu`` (paper scale, one GPU).

``method_config(method, preset, algo)`` gives the static configuration of a method (``None`` for
"<agent> continued") for an agent trained by ``algo``; the improvement budget itself is a
``BudgetConfig`` built from the agent's config. The configurations are the same for every
algorithm except where ``ALGO_PRESETS`` overrides one (PPO's SIL: more SIL updates per train
step, since a PPO train step is a whole iteration).
"""

from __future__ import annotations

import dataclasses
from typing import Any

from utility_jax.baselines.improve import ALIASES, METHODS
from utility_jax.baselines.lir import LIRConfig
from utility_jax.baselines.mask_net import MaskConfig
from utility_jax.baselines.rice import RICEConfig
from utility_jax.baselines.rnd import RNDConfig
from utility_jax.baselines.sil import SILConfig

METHOD_PRESETS: dict[str, dict[str, Any]] = {
    "tiny": {
        "continued": None,
        "rice": RICEConfig(mask=MaskConfig(hidden=(16, 16), num_envs=8, rollout_steps=20,
                                           iterations=2, epochs=2, minibatches=2),
                           rnd=RNDConfig(hidden=(16,), features=8), pool_size=8,
                           fidelity_episodes=4),
        "sil": SILConfig(capacity=1_024, batch_size=32, min_size=32, value_samples=2),
        "lir": LIRConfig(hidden=(16, 16)),
    },
    "cpu": {
        "continued": None,
        "rice": RICEConfig(mask=MaskConfig(num_envs=32, rollout_steps=100, iterations=20),
                           pool_size=64),
        "sil": SILConfig(capacity=50_000, batch_size=128, min_size=256),
        "lir": LIRConfig(),
    },
    "gpu": {
        "continued": None,
        # Mask network: 256 envs x 100 steps x 20 iterations = 512k env steps of explanation.
        "rice": RICEConfig(mask=MaskConfig(num_envs=256, rollout_steps=100, iterations=20,
                                           minibatches=8),
                           pool_size=256),
        "sil": SILConfig(capacity=200_000, batch_size=256, min_size=1_024, updates_per_step=2),
        "lir": LIRConfig(),
    },
}


ALGO_PRESETS: dict[tuple[str, str, str], dict[str, Any]] = {
    # A PPO train step is one iteration (cpu: 4 epochs x 8 minibatches, gpu: 4 x 32 gradient
    # steps): about one SIL update per 8 PPO steps, the off-policy variants' gpu ratio (one SIL
    # update per G = 8 agent updates).
    ("ppo", "cpu", "sil"): {"updates_per_step": 4},
    ("ppo", "gpu", "sil"): {"updates_per_step": 16},
}
"""(algo, preset, method) -> fields of the method's configuration that differ for that agent."""


def method_config(method: str, preset: str, algo: str = "sac") -> Any:
    """The static configuration of ``method`` (a name of ``METHODS`` or an alias) in ``preset``
    for an agent trained by ``algo`` (sac, td3, ppo)."""
    name = ALIASES.get(method, method)
    if name not in METHODS:
        raise ValueError(f"unknown improvement method {method!r}; choose one of "
                         f"{', '.join(sorted(METHODS))}")
    if preset not in METHOD_PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose one of {', '.join(METHOD_PRESETS)}")
    cfg = METHOD_PRESETS[preset][name]
    over = ALGO_PRESETS.get((algo, preset, name))
    return dataclasses.replace(cfg, **over) if over else cfg
