"""Wall time (compile included) and env-step sites of the explanation stage, tiny preset, on CPU."""
import dataclasses
import json
import sys
import tempfile
import time

import jax
import jax.numpy as jnp
from brax.envs.base import Wrapper

import utility_jax
from utility_jax.envs import make_env
from utility_jax.explain import explain_preset, run_explanation


class Count(Wrapper):
    n = 0
    def step(self, s, a):
        Count.n += 1
        return self.env.step(s, a)

task, T, out = sys.argv[1], int(sys.argv[2]), sys.argv[3]
env = Count(make_env(task, delay=20, episode_length=T))
A = env.action_size
agent = lambda obs, key: 0.3 * jnp.tanh(obs[:, :A])   # a fixed deterministic black box
cfg = dataclasses.replace(explain_preset("tiny"), viewer=False)
t = time.perf_counter()
ex = run_explanation(env, agent, cfg, tempfile.mkdtemp(), jax.random.PRNGKey(0))
wall = time.perf_counter() - t
res = dict(package=utility_jax.__file__, task=task, T=T, wall_s=wall, env_step_sites=Count.n,
           parts={k: v for k, v in ex.metrics.items() if k.startswith("time_")},
           jax=jax.__version__, backend=jax.default_backend())
print(json.dumps(res, indent=1))
json.dump(res, open(out, "w"), indent=1)
