"""A watchdog for XLA's CPU runtime wedge: exit, with the resume command, when no CPU is used.

On the CPU backend XLA's intra-op pool can wedge on large vmapped programs: every pool thread
waits inside a batched LAPACK call for work that only those threads could run, the main thread
waits for the result, and the process sits at 0% CPU for good (README, "If a CPU run stops
making progress"; seen in sessions 7, 43, 61 and 68). A run on the CPU backend is never idle
for long otherwise: compiling and computing both use the CPU. So :class:`StallWatch` samples
the process's CPU time (all threads) and calls ``on_stall`` once when, over a window of
``window_s`` wall seconds, it used less than ``min_cpu_fraction`` of one core. The run's hook
(:func:`watch_run`) prints what happened and how to go on, then ends the process with
:data:`EXIT_STALLED`: every finished stage and chunk is on disk, and ``--resume`` under one
core (``taskset -c 0``, where the pool runs such calls inline) continues from them.
"""

from __future__ import annotations

import os
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path

EXIT_STALLED = 75
"""Exit status of a run that the watchdog ended (EX_TEMPFAIL: run it again, resumed)."""


class StallWatch:
    """Call ``on_stall`` once when the process uses almost no CPU for ``window_s`` seconds.

    ``observe`` is the pure decision (tested with made-up clocks); ``start`` runs it on a daemon
    thread every ``poll_s`` seconds with the real clocks.
    """

    def __init__(self, window_s: float, on_stall: Callable[[float], None], *,
                 min_cpu_fraction: float = 0.02, poll_s: float | None = None,
                 cpu_time: Callable[[], float] = time.process_time,
                 wall_time: Callable[[], float] = time.monotonic):
        if not window_s > 0:
            raise ValueError(f"window_s must be > 0 (got {window_s})")
        if not 0 < min_cpu_fraction < 1:
            raise ValueError(f"min_cpu_fraction must be in (0, 1) (got {min_cpu_fraction})")
        self.window_s = float(window_s)
        """Wall seconds over which the CPU use is judged."""
        self.min_cpu_fraction = float(min_cpu_fraction)
        """CPU seconds per wall second (of one core) below which the window is a stall."""
        self.poll_s = float(poll_s if poll_s is not None else min(30.0, window_s / 10))
        """Seconds between two samples of the clocks."""
        self.on_stall = on_stall
        """Called once, with the window's CPU fraction, when a stall is seen."""
        self._cpu_time, self._wall_time = cpu_time, wall_time
        self._samples: deque[tuple[float, float]] = deque()
        self._fired = False
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def observe(self, wall: float, cpu: float) -> bool:
        """Add one sample (wall and process CPU seconds); return True when it shows a stall.

        A stall: some earlier sample lies at least ``window_s`` before this one, and the CPU time
        used since the latest such sample is below ``min_cpu_fraction`` of the wall time between
        them. Fires at most once. A gap of more than three polls since the previous sample means
        the process itself was not running (stopped with SIGSTOP / Ctrl-Z): a wedged process
        still runs this thread on time, so the window starts again there.
        """
        if self._samples and wall - self._samples[-1][0] > 3 * self.poll_s:
            self._samples.clear()
        self._samples.append((wall, cpu))
        # Keep only the newest sample that is at least a window old, and the ones after it.
        while len(self._samples) > 1 and wall - self._samples[1][0] >= self.window_s:
            self._samples.popleft()
        w0, c0 = self._samples[0]
        if self._fired or wall - w0 < self.window_s:
            return False
        fraction = (cpu - c0) / (wall - w0)
        if fraction < self.min_cpu_fraction:
            self._fired = True
            self.on_stall(fraction)
            return True
        return False

    def _loop(self):
        while not self._stop.wait(self.poll_s):
            if self.observe(self._wall_time(), self._cpu_time()):
                return

    def start(self) -> StallWatch:
        """Sample on a daemon thread (it never keeps the process alive); returns self."""
        self._thread = threading.Thread(target=self._loop, name="stall-watch", daemon=True)
        self._thread.start()
        return self

    def stop(self):
        """Stop sampling and wait for the thread to end (idempotent)."""
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join()

    @property
    def running(self) -> bool:
        """Whether the sampling thread is alive."""
        return self._thread is not None and self._thread.is_alive()


def stall_message(run_dir: Path, window_s: float, fraction: float) -> str:
    """What the run prints when the watchdog ends it: the cause and the command to go on."""
    return (
        f"[utility_jax] no progress: the process used {100 * fraction:.1f}% of one core over "
        f"the last {window_s:.0f} s, the XLA CPU runtime's wedge (README, 'If a CPU run stops "
        f"making progress'). Every finished stage and chunk is saved; continue on one core "
        f"with:\n    taskset -c 0 python -m utility_jax.run --resume {run_dir}\n"
        f"(--stall-exit-s 0 turns this watchdog off.) Exit status {EXIT_STALLED}.")


def watch_run(run_dir: Path, window_s: float) -> StallWatch:
    """Start the watchdog of a run: on a stall, print :func:`stall_message` and end the process
    with :data:`EXIT_STALLED` (``os._exit``: the main thread is blocked inside XLA, so no
    exception could reach it)."""

    def on_stall(fraction: float):
        print(stall_message(run_dir, window_s, fraction), file=sys.stderr, flush=True)
        sys.stdout.flush()
        os._exit(EXIT_STALLED)

    return StallWatch(window_s, on_stall).start()
