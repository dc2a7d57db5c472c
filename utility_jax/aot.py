"""Compile a stage's jitted programs ahead of time, several at once, in background threads.

A stage such as the explanation runs a chain of programs (demonstrations, ML-IRL, pi_hat episodes,
Monte-Carlo rollouts, ...) whose input *shapes* are all known before the first one runs. Compiling
them one after the other, each when it is first called, puts every XLA compile (10-30 s for an
MJX program on a GPU host) on the critical path. ``AheadOfTime`` traces each program in the main
thread as soon as its inputs' shapes are known (from the previous program's ``out_info``), then
lowers and compiles it in a worker thread (XLA releases the GIL while it compiles), so that the
compiles overlap each other and the programs that are already running.

The compiled executable is the one ``jax.jit`` would have built for the same arguments, so the
results are bit-identical to calling the jitted function directly.

Usage::

    aot = AheadOfTime(workers=4)
    demos_p = aot.submit(jax.jit(collect), params, key)          # returns at once
    irl_p = aot.submit(jax.jit(train), demos_p.out_info, hp)     # shapes only, no values yet
    demos = demos_p(params, key)                                  # waits for its compile, runs
    st = irl_p(demos, hp)
    aot.close()
"""

from __future__ import annotations

import os
import time
import warnings
from concurrent.futures import Future, ThreadPoolExecutor
from concurrent.futures import TimeoutError as FutureTimeout
from typing import Any, Callable

import jax

from utility_jax.errors import DeviceMemoryError

WAIT_NOTE_S = 60.0
"""A caller blocked this long on a compile hears of it (``AheadOfTime``'s ``on_wait``), and again
after each further as long."""


MEMORY_CHECK_MIN_BYTES = 2**30
"""A program whose temporaries and outputs reach this many bytes checks, before each run, that
the device has them free (``Program.__call__``); smaller ones skip the check."""


def device_memory() -> tuple[int, int] | None:
    """(bytes the default device's allocator may hold, bytes it holds now), or None where the
    backend does not tell (the CPU)."""
    try:
        stats = jax.devices()[0].memory_stats()
    except Exception:  # noqa: BLE001 - a backend without memory statistics
        return None
    if not stats or "bytes_limit" not in stats:
        return None
    return int(stats["bytes_limit"]), int(stats.get("bytes_in_use", 0))


def program_memory(exe: Any) -> dict[str, int] | None:
    """A compiled executable's device bytes from XLA's memory analysis (temporaries, outputs,
    outputs aliased to donated arguments, arguments), or None where the backend has none."""
    try:
        m = exe.memory_analysis()
    except Exception:  # noqa: BLE001 - not every backend analyses memory
        return None
    if m is None:
        return None
    return {"temp": int(m.temp_size_in_bytes), "output": int(m.output_size_in_bytes),
            "alias": int(m.alias_size_in_bytes), "argument": int(m.argument_size_in_bytes)}


class AOTFallbackWarning(UserWarning):
    """A program compiled ahead of time was called with other argument types and recompiled
    (the test suite turns it into an error: a chain whose shapes drift costs a compile)."""


def default_workers() -> int:
    """Compile threads: one per CPU core, at most 8 (a stage has about that many programs)."""
    return max(1, min(8, os.cpu_count() or 1))


class Program:
    """A jitted function traced for given argument shapes and compiling in the background.

    Attributes:
      name: label used in warnings.
      out_info: the output's pytree of ``jax.ShapeDtypeStruct`` (known as soon as it is traced),
        to trace the next program of the chain with.
      fallbacks: how many calls did not match the compiled argument types and ran through
        ``jax.jit`` instead (a recompile; 0 in a well-formed chain, and tests check it).
      compile_s: seconds its lower-and-compile took (None until it has ended).
      waited_s: seconds the caller spent blocked on that compile (0 if it was ready).
      memory: its device bytes (``program_memory``; None until compiled, or where unknown).
      hint: what to tell the user when it would not fit in the device's free memory.
    """

    def __init__(self, name: str, jitted: Callable, future: Future, out_info: Any,
                 on_wait: Callable[[str, float], None] | None = None, hint: str = ""):
        """Made by ``AheadOfTime.submit``."""
        self.name = name
        self.hint = hint
        self.memory: dict[str, int] | None = None
        self.out_info = out_info
        self.fallbacks = 0
        self.compile_s: float | None = None
        self.waited_s = 0.0
        self._jitted = jitted
        self._future = future
        self._on_wait = on_wait

    def compiled(self):
        """The compiled executable (waits for the compile; re-raises a compile error). A wait
        of ``WAIT_NOTE_S`` or more is reported to ``on_wait(name, seconds waited)`` each time."""
        if self._future.done():
            return self._future.result()
        t = time.perf_counter()
        while True:
            try:
                exe = self._future.result(timeout=WAIT_NOTE_S)
                break
            except FutureTimeout:
                if self._on_wait is not None:
                    self._on_wait(self.name, time.perf_counter() - t)
        self.waited_s += time.perf_counter() - t
        return exe

    @property
    def run_bytes(self) -> int | None:
        """Device bytes a run allocates beyond its arguments: temporaries and the outputs not
        aliased to donated arguments (None where unknown)."""
        m = self.memory
        return None if m is None else m["temp"] + m["output"] - m["alias"]

    def check_memory(self) -> None:
        """Raise ``DeviceMemoryError`` when a run would need more than the device has free now
        (an XLA out-of-memory error otherwise, after the programs before it have run)."""
        need = self.run_bytes
        if need is None or need < MEMORY_CHECK_MIN_BYTES:
            return
        dev = device_memory()
        if dev is None:
            return
        limit, used = dev
        if need > limit - used:
            gib = 2.0**30
            raise DeviceMemoryError(
                f"program {self.name!r} needs {need / gib:.2f} GiB of device memory for its "
                f"temporaries and outputs, but {(limit - used) / gib:.2f} GiB of the device's "
                f"{limit / gib:.2f} GiB are free ({used / gib:.2f} GiB hold the arrays alive "
                f"now). {self.hint}".rstrip())

    def __call__(self, *args):
        """Run the compiled program on ``args`` (the shapes it was submitted with), after
        ``check_memory``."""
        exe = self.compiled()
        self.check_memory()
        try:
            return exe(*args)
        except TypeError as e:  # argument structure or types differ from the submitted ones
            self.fallbacks += 1
            warnings.warn(f"ahead-of-time program {self.name!r} called with other argument "
                          f"types than it was compiled for; recompiling with jax.jit ({e})",
                          AOTFallbackWarning, stacklevel=2)
            return self._jitted(*args)


class AheadOfTime:
    """A pool of compile threads for the programs of one stage (see the module docstring)."""

    def __init__(self, workers: int | None = None,
                 on_wait: Callable[[str, float], None] | None = None,
                 on_compiled: Callable[["Program"], None] | None = None):
        """``workers``: compile threads (``default_workers()`` when None); 0 compiles each
        program in the calling thread when it is submitted (no overlap, the same results).
        ``on_wait(name, seconds)``: told while a program's caller has waited ``WAIT_NOTE_S``
        seconds or more for its compile (e.g. to log it). ``on_compiled(program)``: told (from
        the compiling thread) as each compile ends, the program's ``compile_s`` and ``memory``
        set."""
        self.workers = default_workers() if workers is None else int(workers)
        self._on_wait = on_wait
        self._on_compiled = on_compiled
        self._pool = ThreadPoolExecutor(self.workers) if self.workers > 0 else None
        self.programs: list[Program] = []

    def submit(self, jitted: Callable, *args: Any, name: str | None = None,
               hint: str = "") -> Program:
        """Trace ``jitted`` (a ``jax.jit`` function) on ``args`` (arrays or
        ``jax.ShapeDtypeStruct`` pytrees) now, and compile it in a worker thread. ``hint``: the
        remedy a ``DeviceMemoryError`` of this program names."""
        traced = jitted.trace(*args)
        prog: Program

        def compile_():
            t = time.perf_counter()
            exe = traced.lower().compile()
            prog.compile_s = time.perf_counter() - t
            prog.memory = program_memory(exe)
            if self._on_compiled is not None:
                self._on_compiled(prog)
            return exe

        fut: Future = Future()
        prog = Program(name or getattr(jitted, "__name__", "program"), jitted, fut,
                       traced.out_info, self._on_wait, hint)
        if self._pool is None:
            fut.set_result(compile_())
        else:
            prog._future = self._pool.submit(compile_)
        self.programs.append(prog)
        return prog

    def compile_seconds(self) -> dict[str, float]:
        """Each compiled program's compile seconds by name (``Program.compile_s``; a name
        submitted twice keeps the later one)."""
        return {p.name: round(p.compile_s, 2) for p in self.programs if p.compile_s is not None}

    def memory_gib(self) -> dict[str, float]:
        """Each compiled program's ``run_bytes`` in GiB by name, where the backend tells."""
        return {p.name: round(p.run_bytes / 2.0**30, 3) for p in self.programs
                if p.run_bytes is not None}

    @property
    def fallbacks(self) -> int:
        """Calls, over all programs, that had to recompile (see ``Program.fallbacks``)."""
        return sum(p.fallbacks for p in self.programs)

    def close(self, cancel: bool = False) -> None:
        """Wait for the outstanding compiles and stop the threads; ``cancel``: drop the compiles
        not yet started (after an error or an interruption, so that exiting does not wait for
        programs that will never run)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=cancel)

    def __enter__(self) -> "AheadOfTime":
        return self

    def __exit__(self, exc_type, *exc) -> None:
        self.close(cancel=exc_type is not None)
