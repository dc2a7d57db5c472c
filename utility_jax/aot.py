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

WAIT_NOTE_S = 60.0
"""A caller blocked this long on a compile hears of it (``AheadOfTime``'s ``on_wait``), and again
after each further as long."""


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
    """

    def __init__(self, name: str, jitted: Callable, future: Future, out_info: Any,
                 on_wait: Callable[[str, float], None] | None = None):
        """Made by ``AheadOfTime.submit``."""
        self.name = name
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

    def __call__(self, *args):
        """Run the compiled program on ``args`` (the shapes it was submitted with)."""
        exe = self.compiled()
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
                 on_compiled: Callable[[str, float], None] | None = None):
        """``workers``: compile threads (``default_workers()`` when None); 0 compiles each
        program in the calling thread when it is submitted (no overlap, the same results).
        ``on_wait(name, seconds)``: told while a program's caller has waited ``WAIT_NOTE_S``
        seconds or more for its compile (e.g. to log it). ``on_compiled(name, seconds)``: told
        (from the compiling thread) as each compile ends."""
        self.workers = default_workers() if workers is None else int(workers)
        self._on_wait = on_wait
        self._on_compiled = on_compiled
        self._pool = ThreadPoolExecutor(self.workers) if self.workers > 0 else None
        self.programs: list[Program] = []

    def submit(self, jitted: Callable, *args: Any, name: str | None = None) -> Program:
        """Trace ``jitted`` (a ``jax.jit`` function) on ``args`` (arrays or
        ``jax.ShapeDtypeStruct`` pytrees) now, and compile it in a worker thread."""
        traced = jitted.trace(*args)
        prog: Program

        def compile_():
            t = time.perf_counter()
            exe = traced.lower().compile()
            prog.compile_s = time.perf_counter() - t
            if self._on_compiled is not None:
                self._on_compiled(prog.name, prog.compile_s)
            return exe

        fut: Future = Future()
        prog = Program(name or getattr(jitted, "__name__", "program"), jitted, fut,
                       traced.out_info, self._on_wait)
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
