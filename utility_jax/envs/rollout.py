"""A rollout loop that stops once every episode has ended.

A ``lax.scan`` over ``T`` steps steps every env ``T`` times, also after all of its episodes have
ended: at ``T = 1000`` hopper's episodes end after about 120 steps, so nine in ten of the steps
of an evaluation, of ML-IRL's fresh pi_hat episodes and of the Monte-Carlo rollouts add only
terms weighted by ``alive = 0``. :func:`until_all_done` runs the same step function in a
``lax.while_loop`` that also stops when no episode is alive any more; what a caller keeps (sums
weighted by ``alive``, rows marked valid) is the same as the scan's, and the steps it skips cost
nothing. Under ``vmap`` (seeds) the loop runs until the last episode of the batch has ended.

Loops of at most ``SCAN_UP_TO`` steps stay a ``lax.scan``: the while loop compiles slower (on
the dev CPU, hopper's vmapped evaluation took 41 s against the scan's 29 s, session 65), and at
T = 100 most batches have an episode that runs to T, so it would save little there: those
loops step all T steps, as before session 65.
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp

SCAN_UP_TO = 200
"""Loops of at most this many steps are a plain ``lax.scan`` of all of them (module docstring)."""


def until_all_done(step: Callable[[Any, jax.Array], Any], carry: Any, length: int,
                   alive: Callable[[Any], jax.Array]) -> tuple[Any, jax.Array]:
    """``carry = step(carry, t)`` for ``t = 0, 1, ...`` while ``t < length`` and some entry of
    ``alive(carry)`` (the episodes' alive flags, 1 until an episode ends) is above 0; all
    ``length`` steps when ``length <= SCAN_UP_TO``.

    The caller's ``step`` must leave what it returns unchanged for episodes whose alive flag is 0
    (their terms weighted by it), so that stopping early equals ``length`` steps of a scan.
    Returns (the final carry, the number of steps run, an int32 scalar)."""
    if length <= SCAN_UP_TO:
        carry, _ = jax.lax.scan(lambda c, t: (step(c, t), None), carry,
                                jnp.arange(length, dtype=jnp.int32))
        return carry, jnp.asarray(length, jnp.int32)

    def cond(c):
        t, inner = c
        return (t < length) & jnp.any(alive(inner) > 0)

    def body(c):
        t, inner = c
        return t + 1, step(inner, t)

    t, carry = jax.lax.while_loop(cond, body, (jnp.zeros((), jnp.int32), carry))
    return carry, t


def rows_until_all_done(step: Callable[[Any, jax.Array], tuple[Any, Any]], carry: Any,
                        length: int, alive: Callable[[Any], jax.Array]) -> tuple[Any, Any, Any]:
    """:func:`until_all_done` for a step that also emits a row per step, ``step(carry, t) ->
    (carry, row)``, like ``lax.scan``'s: returns (the final carry, the rows stacked on a leading
    axis of ``length``, the number of steps run). Rows of the steps not run are zeros; the caller
    marks them invalid (their alive flag is 0)."""
    if length <= SCAN_UP_TO:
        carry, rows = jax.lax.scan(step, carry, jnp.arange(length, dtype=jnp.int32))
        return carry, rows, jnp.asarray(length, jnp.int32)
    row_shape = jax.eval_shape(lambda c: step(c, jnp.zeros((), jnp.int32))[1], carry)
    rows0 = jax.tree_util.tree_map(lambda s: jnp.zeros((length,) + s.shape, s.dtype), row_shape)

    def step_rows(c, t):
        inner, rows = c
        inner, row = step(inner, t)
        rows = jax.tree_util.tree_map(lambda r, x: r.at[t].set(x), rows, row)
        return inner, rows

    (carry, rows), t = until_all_done(step_rows, (carry, rows0), length,
                                      lambda c: alive(c[0]))
    return carry, rows, t
