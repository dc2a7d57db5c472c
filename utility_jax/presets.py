"""Named budgets: `cpu` (fits a 2-core laptop-class CPU), `gpu` (paper scale on one GPU), `tiny`
(tests). `auto` picks `gpu` when JAX sees a GPU, else `cpu`."""

from __future__ import annotations

import jax

from utility_jax.agents.train import SACConfig

AGENT_PRESETS: dict[str, SACConfig] = {
    # Small enough that the agent stage takes a few minutes on 2 CPU cores.
    "cpu": SACConfig(num_envs=32, batch_size=128, grad_updates_per_step=2, buffer_size=100_000,
                     learning_starts=1_024, total_env_steps=1_024 + 32 * 50 * 30,
                     steps_per_chunk=50, eval_episodes=8, hidden=(64, 64)),
    # Paper scale on one GPU: Brax SAC's ant configuration (256 envs, 8 updates/step, batch 256).
    "gpu": SACConfig(num_envs=256, batch_size=256, grad_updates_per_step=8, buffer_size=1_000_000,
                     learning_starts=10_240, total_env_steps=10_240 + 256 * 200 * 20,
                     steps_per_chunk=200, eval_episodes=32, hidden=(256, 256)),
    # For tests: seconds on CPU.
    "tiny": SACConfig(num_envs=4, batch_size=16, grad_updates_per_step=1, buffer_size=512,
                      learning_starts=8, total_env_steps=8 + 4 * 5 * 2, steps_per_chunk=5,
                      eval_episodes=2, hidden=(16, 16)),
}


def agent_preset(algo: str, name: str):
    """The base agent's config of ``algo`` (sac, ppo, td3) in preset ``name`` (cpu, gpu, tiny).

    TD3 uses the SAC preset's sizes. PPO's rollout width is chosen so that one iteration (or a
    whole number of them) collects exactly one chunk of the improvement stage's env steps, so
    that "PPO continued" can spend the same budget as every other method."""
    from utility_jax.agents.ppo import PPOConfig
    from utility_jax.agents.td3 import TD3Config

    if name not in AGENT_PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose one of {', '.join(AGENT_PRESETS)}")
    sac = AGENT_PRESETS[name]
    if algo == "sac":
        return sac
    if algo == "td3":
        keep = ("num_envs", "batch_size", "grad_updates_per_step", "buffer_size", "learning_starts",
                "total_env_steps", "steps_per_chunk", "eval_episodes", "hidden", "discount", "tau")
        return TD3Config(**{k: getattr(sac, k) for k in keep})
    if algo == "ppo":
        return {
            # 64 x 25 = 1,600 env steps per iteration (= one cpu improvement chunk); 10 per chunk.
            "cpu": PPOConfig(num_envs=64, unroll_length=25, num_minibatches=8, update_epochs=4,
                             iterations_per_chunk=10, total_env_steps=64 * 25 * 10 * 12,
                             eval_episodes=8, policy_hidden=(32, 32), value_hidden=(64, 64)),
            # Brax-like: 2048 x 25 = 51,200 env steps per iteration (= one gpu improvement chunk).
            "gpu": PPOConfig(num_envs=2048, unroll_length=25, num_minibatches=32, update_epochs=4,
                             iterations_per_chunk=10, total_env_steps=2048 * 25 * 10 * 20,
                             eval_episodes=32),
            "tiny": PPOConfig(num_envs=4, unroll_length=10, num_minibatches=2, update_epochs=1,
                              iterations_per_chunk=1, total_env_steps=4 * 10 * 2, eval_episodes=2,
                              policy_hidden=(16, 16), value_hidden=(16, 16)),
        }[name]
    raise ValueError(f"unknown agent algorithm {algo!r}; choose one of sac, ppo, td3")


def improve_preset(name: str):
    """UTILITY's improvement budget for a preset (see ImproveConfig)."""
    from utility_jax.improve import ImproveConfig

    sac = {
        # 16 envs x 2 middle steps x 50 iterations = 1,600 env steps per chunk, 10 chunks.
        "cpu": SACConfig(num_envs=16, batch_size=128, grad_updates_per_step=2, buffer_size=50_000,
                         learning_starts=512, total_env_steps=512 + 16 * 2 * 50 * 10,
                         steps_per_chunk=50, eval_episodes=8, hidden=(64, 64)),
        # 256 envs x 2 middle steps x 100 iterations = 51,200 env steps per chunk, 10 chunks.
        "gpu": SACConfig(num_envs=256, batch_size=256, grad_updates_per_step=8,
                         buffer_size=1_000_000, learning_starts=10_240,
                         total_env_steps=10_240 + 256 * 2 * 100 * 10, steps_per_chunk=100,
                         eval_episodes=32, hidden=(256, 256)),
        "tiny": SACConfig(num_envs=4, batch_size=16, grad_updates_per_step=1, buffer_size=512,
                          learning_starts=8, total_env_steps=8 + 4 * 2 * 5 * 2, steps_per_chunk=5,
                          eval_episodes=2, hidden=(16, 16)),
    }[name]
    critic = {"cpu": (64, 64), "gpu": (256, 256), "tiny": (16, 16)}[name]
    return ImproveConfig(sac=sac, eval_critic_hidden=critic)


def resolve_preset(name: str) -> str:
    """The concrete preset name for `name` ('auto' -> 'gpu' if a GPU is visible, else 'cpu')."""
    if name == "auto":
        return "gpu" if jax.default_backend() == "gpu" else "cpu"
    if name not in AGENT_PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose one of auto, {', '.join(AGENT_PRESETS)}")
    return name
