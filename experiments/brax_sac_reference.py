"""Reference learning curve: Brax 0.14.2's own SAC at our `cpu` agent preset, on the dense task.

`experiments/sac_decay_probe.py` found that our SAC's deterministic return on ant (T = 100) rises to
about 90 and then falls, dense and delayed alike. This script runs Brax's SAC (`brax.training.
agents.sac.train`) on the same Brax task at the same sizes (envs, batch, updates per step, replay,
warm-up, 64x64 networks, learning rate 3e-4 for actor, critic and temperature, temperature from 1,
target entropy -0.5 |A|, discount 0.99, deterministic evaluation) so that the shape of the curve can
be compared with a reference implementation in the same run conditions.

    python experiments/brax_sac_reference.py --seeds 2 --chunks 45 --out results/cpu/sac_decay/brax_dense.json
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
import time
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from sac_throughput import _shim_device_put_replicated  # noqa: E402

from utility_jax.presets import AGENT_PRESETS  # noqa: E402


def main() -> None:
    """Run Brax's SAC for each seed and write the evaluation curve (JSON after every seed)."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--task", default="ant")
    p.add_argument("--episode-length", type=int, default=100)
    p.add_argument("--preset", default="cpu")
    p.add_argument("--seeds", type=int, default=2)
    p.add_argument("--chunks", type=int, default=45, help="evaluations after the warm-up")
    p.add_argument("--normalize-observations", action="store_true",
                   help="Brax's running observation normalisation (its tuned ant config uses it)")
    p.add_argument("--reward-scaling", type=float, default=1.0)
    p.add_argument("--discounting", type=float, default=None,
                   help="discount (default: the preset's, 0.99)")
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args()

    from brax import envs as brax_envs
    from brax.training.agents.sac import networks as sac_networks
    from brax.training.agents.sac import train as brax_sac

    _shim_device_put_replicated(getattr(brax_sac, "_PMAP_AXIS_NAME", "i"))
    cfg = AGENT_PRESETS[args.preset]
    env = brax_envs.get_environment(args.task, backend="mjx")
    steps = cfg.learning_starts + cfg.steps_per_env_chunk * args.chunks
    record = {"task": args.task, "episode_length": args.episode_length, "preset": args.preset,
              "num_timesteps": steps, "normalize_observations": args.normalize_observations,
              "reward_scaling": args.reward_scaling, "discounting": args.discounting,
              "device": str(jax.devices()[0]), "jax": jax.__version__,
              "seeds": {}}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    for seed in range(args.seeds):
        curve = []
        t0 = time.time()

        def progress(step, metrics, curve=curve, t0=t0, seed=seed):
            curve.append({"env_steps": int(step), "wall_s": round(time.time() - t0, 1),
                          "eval_return": float(metrics.get("eval/episode_reward", np.nan)),
                          "eval_forward": float(metrics.get("eval/episode_reward_forward", np.nan)),
                          "eval_ctrl": float(metrics.get("eval/episode_reward_ctrl", np.nan)),
                          "eval_survive": float(metrics.get("eval/episode_reward_survive",
                                                            np.nan))})
            print(f"seed {seed} step {step:7d} return {curve[-1]['eval_return']:7.1f} "
                  f"ctrl {curve[-1]['eval_ctrl']:7.1f}", flush=True)

        brax_sac.train(
            environment=env, num_timesteps=steps, episode_length=args.episode_length,
            num_envs=cfg.num_envs, batch_size=cfg.batch_size,
            grad_updates_per_step=cfg.grad_updates_per_step, min_replay_size=cfg.learning_starts,
            max_replay_size=cfg.buffer_size, num_evals=args.chunks + 1, num_eval_envs=16,
            learning_rate=3e-4, tau=cfg.tau, deterministic_eval=True,
            discounting=cfg.discount if args.discounting is None else args.discounting,
            normalize_observations=args.normalize_observations,
            reward_scaling=args.reward_scaling,
            seed=seed, network_factory=functools.partial(sac_networks.make_sac_networks,
                                                         hidden_layer_sizes=cfg.hidden),
            progress_fn=progress)
        record["seeds"][str(seed)] = curve
        args.out.write_text(json.dumps(record, indent=1))


if __name__ == "__main__":
    main()
