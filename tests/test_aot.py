"""``utility_jax.aot``: programs compiled ahead of time, in threads, on a chain of output shapes."""

from __future__ import annotations

import threading

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from utility_jax import aot as aot_mod
from utility_jax.aot import AheadOfTime


def _chain():
    first = jax.jit(lambda x, k: {"y": jnp.sin(x) @ x.T + jax.random.normal(k, (4, 4)),
                                  "n": jnp.asarray(2.0)})  # "n" is weakly typed
    second = jax.jit(lambda d, s: jnp.tanh(d["y"] * d["n"]).sum(0) * s, donate_argnums=(0,))
    return first, second


@pytest.mark.parametrize("workers", [0, 2])
def test_a_chain_compiled_ahead_equals_calling_jit_bit_for_bit(workers):
    first, second = _chain()
    x, k, s = jnp.arange(12.0).reshape(4, 3) / 7, jax.random.PRNGKey(3), jnp.float32(0.5)
    with AheadOfTime(workers) as aot:
        p1 = aot.submit(first, x, k, name="first")
        # The second program is traced on the first one's output shapes, before it has run.
        p2 = aot.submit(second, p1.out_info, s, name="second")
        got = p2(p1(x, k), s)
    want = second(first(x, k), s)
    np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    assert aot.fallbacks == 0


def test_a_call_with_other_argument_types_recompiles_and_is_counted():
    first, _ = _chain()
    x, k = jnp.ones((4, 3)), jax.random.PRNGKey(0)
    with AheadOfTime(1) as aot:
        p = aot.submit(first, x, k)
        with pytest.warns(UserWarning, match="other argument types"):
            out = p(jnp.ones((4, 3), jnp.float16), k)
    assert aot.fallbacks == 1 and out["y"].shape == (4, 4)


def test_a_compile_error_is_raised_at_the_call():
    bad = jax.jit(lambda x: x @ x)  # (4, 3) @ (4, 3): fails while tracing, at submit
    with AheadOfTime(1) as aot, pytest.raises(TypeError):
        aot.submit(bad, jnp.ones((4, 3)))


def test_an_error_inside_the_pool_drops_the_compiles_not_yet_started():
    from concurrent.futures import CancelledError

    def slow(x):  # a long program: its compile keeps the only worker busy
        for i in range(300):
            x = jnp.sin(x @ x.T + i)[:, :3]
        return x

    x = jnp.ones((4, 3))
    with pytest.raises(RuntimeError, match="stop"), AheadOfTime(1) as aot:
        aot.submit(jax.jit(slow), x)
        last = aot.submit(jax.jit(lambda y: y + 1), x)
        raise RuntimeError("stop")
    with pytest.raises(CancelledError):
        last.compiled()


def test_a_blocked_caller_is_told_and_the_compile_times_are_kept(monkeypatch):
    """A call that waits on its compile reports the wait to ``on_wait`` every WAIT_NOTE_S
    seconds, ``on_compiled`` hears of the compile's end, and the program keeps its compile and
    wait times."""
    monkeypatch.setattr(aot_mod, "WAIT_NOTE_S", 0.02)
    notes, compiled = [], []
    release = threading.Event()
    with AheadOfTime(1, on_wait=lambda name, s: notes.append((name, s)),
                     on_compiled=lambda p: compiled.append((p.name, p.compile_s))) as aot:
        aot._pool.submit(release.wait)  # the only compile thread is busy until released
        prog = aot.submit(jax.jit(lambda x: x * 2.0), jnp.ones(3), name="double")
        threading.Timer(0.2, release.set).start()
        out = prog(jnp.ones(3))
    np.testing.assert_array_equal(np.asarray(out), 2.0 * np.ones(3))
    assert notes and all(n == "double" for n, _ in notes)
    assert notes[-1][1] >= 0.02 and prog.waited_s >= 0.15
    assert prog.compile_s is not None and aot.compile_seconds() == {
        "double": round(prog.compile_s, 2)}
    assert compiled == [("double", prog.compile_s)]  # told once, as the compile ended
    waited, n_notes = prog.waited_s, len(notes)
    prog(jnp.ones(3))  # compiled now: no wait, no note
    assert prog.waited_s == waited and len(notes) == n_notes


def test_a_program_that_would_not_fit_in_free_device_memory_raises_its_remedy(monkeypatch):
    """XLA's memory analysis is kept per program; a run needing more than the device has free
    raises ``DeviceMemoryError`` naming the program, the sizes and its hint, before it runs;
    with room, or where the backend reports no memory (the CPU), it runs."""
    from utility_jax.errors import DeviceMemoryError

    monkeypatch.setattr(aot_mod, "MEMORY_CHECK_MIN_BYTES", 0)
    with AheadOfTime(1) as aot:
        prog = aot.submit(jax.jit(lambda x: jnp.tile(x, 1000)), jnp.ones(256),
                          name="tile", hint="Use smaller tiles.")
        prog.compiled()
        assert prog.memory is not None and prog.memory["output"] == 4 * 256 * 1000
        assert prog.run_bytes >= 4 * 256 * 1000
        assert aot.memory_gib()["tile"] == round(prog.run_bytes / 2**30, 3)
        monkeypatch.setattr(aot_mod, "device_memory", lambda: (2**20 + 10, 2**20))
        with pytest.raises(DeviceMemoryError, match=r"'tile' needs 0\.00 GiB.*Use smaller tiles"):
            prog(jnp.ones(256))
        monkeypatch.setattr(aot_mod, "device_memory", lambda: (2**30, 2**20))
        assert prog(jnp.ones(256)).shape == (256_000,)
        monkeypatch.setattr(aot_mod, "device_memory", lambda: None)
        assert prog(jnp.ones(256)).shape == (256_000,)
