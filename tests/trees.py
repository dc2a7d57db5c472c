"""Pytree comparisons shared by the tests (imported as ``from trees import ...``)."""

from __future__ import annotations

import jax
import numpy as np


def trees_differ(a, b) -> bool:
    """True when any leaf of ``a`` differs from the matching leaf of ``b`` (same structure)."""
    return any(not np.array_equal(np.asarray(x), np.asarray(y))
               for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True))


def assert_trees_equal(a, b) -> None:
    """Assert the same tree structure and bit-identical leaves."""
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
