"""A rollout loop that stops once every episode has ended.

A ``lax.scan`` over ``T`` steps steps every env ``T`` times, also after all of its episodes have
ended: at ``T = 1000`` hopper's episodes end after about 120 steps, so nine in ten of the steps
of an evaluation, of ML-IRL's fresh pi_hat episodes and of the Monte-Carlo rollouts add only
terms weighted by ``alive = 0``. :func:`until_all_done` runs the same step function in a
``lax.while_loop`` that also stops when no episode is alive any more; what a caller keeps (sums
weighted by ``alive``, rows marked valid) is the same as the scan's, and the steps it skips cost
nothing. Under ``vmap`` (seeds) the loop runs until the last episode of the batch has ended.
It checks between chunks of ``CHUNK`` (25) scanned steps, not after each step: under ``vmap``
a while loop with a batched condition selects its whole carry (the envs' states) every
iteration. On halfcheetah, whose episodes never end early, a per-step loop ran at 0.76x
(evaluation) and 0.59x (episodes with rows) of the scan's speed, the chunked one at 0.76x and
0.71x (dev CPU, session 65): there the stop costs time. After the last end it runs at most
the rest of its chunk.

Loops of at most ``SCAN_UP_TO`` steps stay a ``lax.scan``: the while loop compiles slower (on
the dev CPU, hopper's vmapped evaluation took 41 s against the scan's 29 s, session 65), and at
T = 100 most batches have an episode that runs to T, so it would save little there: those
loops step all T steps, as before session 65.

Tasks whose episodes cannot end before the time limit (halfcheetah, reacher, pusher, the
point-mass probe, hopper with ``terminate_when_unhealthy=False``) also keep the scan: there
the loop would never stop early and costs time (halfcheetah's evaluation ran at 0.77x of the
scan's speed on an H100, session 66). :func:`episodes_can_end` tells them apart by tracing the
task's step, and :func:`stops_early` is the choice the callers pass as ``stop``.
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp
from jax.extend.core import Literal

SCAN_UP_TO = 200
"""Loops of at most this many steps are a plain ``lax.scan`` of all of them (module docstring)."""

CHUNK = 25
"""Steps scanned between two checks for a live episode, at most (``chunk_size``)."""


def episodes_can_end(env: Any) -> bool:
    """Whether an episode of ``env`` can end before its time limit: whether the raw task's
    ``done`` after ``step(reset(key), action)`` depends on the key or the action (it does for
    hopper, walker2d and ant; halfcheetah's is the constant 0). Decided from the traced program,
    nothing is run; a constant ``done`` counts as never ending (a task done after every step
    runs the scan, which is correct, only not faster). ``env``: a ``make_env`` env (its
    ``raw_env`` is traced, once: ``TaskEnv.episodes_can_end``) or any env with ``reset``,
    ``step`` and ``action_size``."""
    cached = getattr(env, "episodes_can_end", None)
    if isinstance(cached, bool):
        return cached
    raw = getattr(env, "raw_env", env)

    def done_after_one_step(key, action):
        return raw.step(raw.reset(key), action).done

    jaxpr = jax.make_jaxpr(done_after_one_step)(
        jax.random.PRNGKey(0), jnp.zeros((int(raw.action_size),), jnp.float32)).jaxpr
    return _depends_on_inputs(jaxpr)


def _depends_on_inputs(jaxpr: Any) -> bool:
    """Whether the (single) output of ``jaxpr`` depends on any of its inputs: a walk back over
    its equations (an equation's outputs count as depending on all of its inputs)."""
    inputs = set(jaxpr.invars)
    needed = {v for v in jaxpr.outvars if not _is_literal(v)}
    for eqn in reversed(jaxpr.eqns):
        if any(v in needed for v in eqn.outvars):
            needed.update(v for v in eqn.invars if not _is_literal(v))
    return bool(needed & inputs)


def _is_literal(v: Any) -> bool:
    """A constant written into the program (``jax.extend.core.Literal``, unhashable), not a
    variable."""
    return isinstance(v, Literal)


def stops_early(env: Any, length: int) -> bool:
    """The loop of ``length`` steps of ``env`` is a while loop that stops once every episode has
    ended: ``length > SCAN_UP_TO`` (read at call) and :func:`episodes_can_end`; else a scan."""
    return length > SCAN_UP_TO and episodes_can_end(env)


def chunk_size(length: int, target: int | None = None) -> int:
    """Steps per chunk of a loop of ``length`` steps: the largest divisor of ``length`` that is
    at most ``target`` (default ``CHUNK``)."""
    target = CHUNK if target is None else target
    return next(d for d in range(min(target, length), 0, -1) if length % d == 0)


def until_all_done(step: Callable[[Any, jax.Array], Any], carry: Any, length: int,
                   alive: Callable[[Any], jax.Array],
                   stop: bool | None = None) -> tuple[Any, jax.Array]:
    """``carry = step(carry, t)`` for ``t = 0, 1, ...`` in chunks of ``chunk_size(length)``
    scanned steps while ``t < length`` and, before each chunk, some entry of ``alive(carry)``
    (the episodes' alive flags, 1 until an episode ends) is above 0; all ``length`` steps in a
    scan when ``stop`` is False (the callers pass :func:`stops_early`; None: ``length >
    SCAN_UP_TO``).

    The caller's ``step`` must leave what it returns unchanged for episodes whose alive flag is 0
    (their terms weighted by it), so that stopping early equals ``length`` steps of a scan.
    Returns (the final carry, the number of steps run, an int32 scalar)."""
    carry, _, t = rows_until_all_done(lambda c, t: (step(c, t), None), carry, length, alive,
                                      stop)
    return carry, t


def rows_until_all_done(step: Callable[[Any, jax.Array], tuple[Any, Any]], carry: Any,
                        length: int, alive: Callable[[Any], jax.Array],
                        stop: bool | None = None) -> tuple[Any, Any, Any]:
    """:func:`until_all_done` for a step that also emits a row per step, ``step(carry, t) ->
    (carry, row)``, like ``lax.scan``'s: returns (the final carry, the rows stacked on a leading
    axis of ``length``, the number of steps run). Rows of the chunks not run are zeros; the
    caller marks them invalid (their alive flag is 0)."""
    if not (length > SCAN_UP_TO if stop is None else stop):
        carry, rows = jax.lax.scan(step, carry, jnp.arange(length, dtype=jnp.int32))
        return carry, rows, jnp.asarray(length, jnp.int32)
    c = chunk_size(length)
    n = length // c
    row_shape = jax.eval_shape(lambda x: step(x, jnp.zeros((), jnp.int32))[1], carry)
    rows0 = jax.tree_util.tree_map(lambda s: jnp.zeros((n, c) + s.shape, s.dtype), row_shape)

    def cond(x):
        k, inner, _ = x
        return (k < n) & jnp.any(alive(inner) > 0)

    def body(x):
        # One chunk: c steps in a scan (under vmap a while loop with a batched condition selects
        # its whole carry each iteration; per chunk, not per step, that costs little).
        k, inner, rows = x
        inner, block = jax.lax.scan(step, inner, k * c + jnp.arange(c, dtype=jnp.int32))
        rows = jax.tree_util.tree_map(lambda r, b: r.at[k].set(b), rows, block)
        return k + 1, inner, rows

    k, carry, rows = jax.lax.while_loop(cond, body, (jnp.zeros((), jnp.int32), carry, rows0))
    rows = jax.tree_util.tree_map(lambda r: r.reshape((length,) + r.shape[2:]), rows)
    return carry, rows, k * c
