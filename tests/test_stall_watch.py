"""The CPU-wedge watchdog (utility_jax.stall_watch) and its use by `python -m utility_jax.run`."""

from __future__ import annotations

import subprocess
import sys
import threading
import time

import pytest

from utility_jax import run, stall_watch
from utility_jax.stall_watch import EXIT_STALLED, StallWatch


def _feed(watch, samples):
    """Observe (wall, cpu) samples in turn; return the walls at which a stall was reported."""
    return [w for w, c in samples if watch.observe(w, c)]


def test_observe_fires_once_after_a_whole_window_without_cpu():
    seen = []
    watch = StallWatch(100.0, seen.append, min_cpu_fraction=0.02)
    busy = [(t, 0.9 * t) for t in range(0, 200, 10)]           # 0.9 cores: never a stall
    idle = [(t, 0.9 * 190 + 0.001 * (t - 190)) for t in range(200, 400, 10)]
    assert _feed(watch, busy) == []
    # The CPU stops at wall 190: the first window that holds no busy second ends at 290.
    assert _feed(watch, idle) == [290]
    assert len(seen) == 1 and seen[0] == pytest.approx(0.001)
    assert _feed(watch, [(500, 171.0), (700, 171.0)]) == []    # at most once


def test_observe_does_not_fire_on_a_short_pause_or_low_but_real_use():
    watch = StallWatch(100.0, lambda f: None, min_cpu_fraction=0.02)
    pause = ([(t, 10.0) for t in range(0, 90, 10)]
             + [(t, 10.0 + (t - 90)) for t in range(90, 300, 10)])
    assert _feed(watch, pause) == []                            # 90 s idle < the 100 s window
    slow = StallWatch(100.0, lambda f: None, min_cpu_fraction=0.02)
    assert _feed(slow, [(t, 0.05 * t) for t in range(0, 1000, 10)]) == []  # 5% of a core
    # A process stopped (Ctrl-Z) for 250 s: its watch thread did not run, so no report; once it
    # runs again, a whole new window without CPU is needed.
    stopped = StallWatch(100.0, lambda f: None, min_cpu_fraction=0.02)
    assert _feed(stopped, [(0, 0.0), (250, 0.0)]) == []
    assert _feed(stopped, [(t, 0.0) for t in range(260, 400, 10)]) == [350]


def test_bad_settings_are_refused():
    with pytest.raises(ValueError, match="window_s must be > 0"):
        StallWatch(0, lambda f: None)
    with pytest.raises(ValueError, match="min_cpu_fraction"):
        StallWatch(10, lambda f: None, min_cpu_fraction=1.5)


def test_thread_reports_a_sleeping_process_and_not_a_busy_one():
    fired = threading.Event()
    watch = StallWatch(0.5, lambda f: fired.set(), poll_s=0.05).start()
    try:
        t_end = time.monotonic() + 1.0
        while time.monotonic() < t_end:                         # a busy second: no report
            sum(i * i for i in range(1000))
        assert not fired.is_set()
        assert fired.wait(5.0)                                  # then asleep: reported
    finally:
        watch.stop()
    assert not watch.running


def test_a_stalled_run_exits_with_the_documented_status_and_resume_command(tmp_path):
    code = ("import time; from pathlib import Path; from utility_jax.stall_watch import watch_run;"
            f"watch_run(Path({str(tmp_path / 'r')!r}), 1.0); time.sleep(60)")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=50)
    assert p.returncode == EXIT_STALLED
    assert f"taskset -c 0 python -m utility_jax.run --resume {tmp_path / 'r'}" in p.stderr
    assert "--stall-exit-s 0" in p.stderr


def test_run_starts_the_watchdog_on_cpu_stops_it_on_return_and_validates_it(tmp_path,
                                                                            monkeypatch):
    args = ["--task", "point_mass", "--delay", "5", "--episode-length", "10", "--preset",
            "tiny", "--no-progress", "--agent-only", "--out", str(tmp_path)]
    with pytest.raises(SystemExit, match="--stall-exit-s must be >= 0"):
        run.main(args + ["--name", "neg", "--stall-exit-s", "-1"])
    started = []

    def spy(run_dir, window_s):
        started.append(stall_watch.StallWatch(window_s, lambda f: None).start())
        started[-1].run_dir = run_dir
        return started[-1]

    monkeypatch.setattr(stall_watch, "watch_run", spy)
    d = run.main(args + ["--name", "w", "--stop-after-chunks", "1"])
    assert len(started) == 1 and started[0].window_s == 600.0 and started[0].run_dir == d
    assert not started[0].running and not run._WATCHES         # stopped when main returned
    run.main(["--resume", str(d), "--no-progress", "--stall-exit-s", "0"])
    assert len(started) == 1                                    # 0: no watchdog
