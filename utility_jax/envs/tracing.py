"""``TraceCounter``: an env wrapper that counts how often ``step`` and ``reset`` are traced.

Every ``lax.scan`` body (or eager call) that steps the env traces ``env.step`` once, and each such
trace is compiled separately by XLA: on MJX tasks an env-step site costs tens of seconds of
compilation on a GPU. The count of traces over a stage is therefore the number of env-step
programs the stage compiles, a machine-independent measure of its compile cost (used by the
explanation stage's test and by ``benchmarks/explain_throughput.py``).
"""

from __future__ import annotations

import jax
from brax.envs.base import State, Wrapper


class TraceCounter(Wrapper):
    """Delegates everything to ``env``; counts the (trace-time) calls of ``step`` and ``reset``.

    Attributes:
      step_traces: number of times ``step`` was called (under ``jit``/``scan``: traced).
      reset_traces: the same for ``reset``.
      step_sites: one label per ``step`` call, the innermost caller outside JAX and this module
        (``file:function``), to tell where each compiled env-step site comes from.
    """

    def __init__(self, env):
        """Wrap ``env`` (a ``make_env`` env)."""
        super().__init__(env)
        self.step_traces = 0
        self.reset_traces = 0
        self.step_sites: list[str] = []

    def reset(self, key: jax.Array) -> State:
        """``env.reset``, counted."""
        self.reset_traces += 1
        return self.env.reset(key)

    def step(self, state: State, action: jax.Array) -> State:
        """``env.step``, counted with its call site."""
        self.step_traces += 1
        self.step_sites.append(_caller())
        return self.env.step(state, action)


def _caller() -> str:
    import inspect

    for fr in inspect.stack()[2:]:
        f = fr.filename
        if "utility_jax" in f and not f.endswith("tracing.py"):
            return f"{f.rsplit('utility_jax/', 1)[-1]}:{fr.function}"
    return "?"
