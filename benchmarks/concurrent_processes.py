"""Wall time of N pipeline processes run at once on one device, against one alone (--jobs).

``experiments/paper_tables.py --jobs N`` runs up to N methods at once, each in a process of its
own, because a method's stage under the gpu preset is mostly its compile (session 37: RICE+
constraint 2.4 s per chunk after the first, 44 s for the first), which is host CPU work that a
many-core host can overlap. This measures that premise with a short but real pipeline process
(``python -m utility_jax.run --agent-only`` for ``--env-steps`` env steps: the agent's init and
chunk compiles, its chunks, the evaluation's compile and run): one process alone, then N at
once, for each N of ``--jobs``; each process has a fresh, empty XLA compilation cache, so none
is served another's compile. The ratio ``N x wall(1) / wall(N)`` is how many processes' work the
device does in the time of one (N when they overlap perfectly, 1 when they do not overlap).

    python benchmarks/concurrent_processes.py --task hopper --preset gpu --jobs 1 4 8 \\
        --out results/bench/concurrent_processes_gpu.json
    python benchmarks/concurrent_processes.py --task point_mass --preset tiny --env-steps 48 \\
        --jobs 1 2 --out /tmp/conc.json     # a quick check on a CPU

Prints a table and writes JSON (after every batch, so a run cut short keeps the batches done).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def batch(n: int, argv: list[str], root: Path) -> dict:
    """Start ``n`` processes of ``python -m utility_jax.run argv`` at once, each with its own
    run directory and empty compilation cache, and wait for all. Returns the batch's wall time,
    each process's wall time and exit status."""
    procs = []
    t0 = time.perf_counter()
    for i in range(n):
        d = root / f"n{n}_{i}"
        (d / "cache").mkdir(parents=True)
        env = {**os.environ, "JAX_COMPILATION_CACHE_DIR": str(d / "cache")}
        env.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")  # n processes share the device
        log = open(d / "log.txt", "w")
        procs.append((subprocess.Popen(
            [sys.executable, "-m", "utility_jax.run", *argv, "--out", str(d), "--name", "run"],
            stdout=log, stderr=subprocess.STDOUT, env=env), time.perf_counter(), log, d))
    walls, codes = [], []
    for p, t, log, d in procs:
        codes.append(p.wait())
        walls.append(time.perf_counter() - t)
        log.close()
        if p.returncode:
            print((d / "log.txt").read_text()[-3000:], file=sys.stderr)
    return {"jobs": n, "wall_s": time.perf_counter() - t0, "process_wall_s": walls,
            "exit_codes": codes}


def _device(log: Path) -> str | None:
    """The device a process ran on, from its first line (``... preset=gpu (gpu: NVIDIA H200)``;
    this process imports no JAX, so as not to hold device memory the others need)."""
    m = re.search(r"\((\w+): ([^)]*)\) seeds=", log.read_text())
    return f"{m.group(1)}: {m.group(2)}" if m else None


def main(argv: list[str] | None = None) -> None:
    """Command-line entry (see the module docstring)."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--task", default="hopper")
    p.add_argument("--preset", default="gpu")
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--env-steps", type=int, default=61_440,
                   help="the agent's env steps per process (gpu preset: 10,240 before learning, "
                        "then one chunk of 51,200)")
    p.add_argument("--jobs", type=int, nargs="+", default=[1, 4, 8],
                   help="processes at once, one batch each (1 first: the reference)")
    p.add_argument("--budget-s", type=float, default=None,
                   help="skip a batch when less than twice the last batch's wall is left")
    p.add_argument("--out", type=Path, default=Path("results/bench/concurrent_processes.json"))
    a = p.parse_args(argv)
    if not a.jobs or a.jobs[0] != 1 or any(n < 1 for n in a.jobs):
        p.error("--jobs must start with 1 (the reference) and hold positive counts")
    run_argv = ["--task", a.task, "--preset", a.preset, "--seeds", str(a.seeds), "--agent-only",
                "--total-env-steps", str(a.env_steps), "--no-progress"]
    result = {"benchmark": "concurrent_processes", "task": a.task, "preset": a.preset,
              "seeds": a.seeds, "env_steps": a.env_steps, "device": None,
              "host": platform.node(), "cpus": os.cpu_count(),
              "command": "python -m utility_jax.run " + " ".join(run_argv), "batches": []}
    root = Path(tempfile.mkdtemp(prefix="conc_bench_"))
    t_start = time.perf_counter()
    try:
        for n in a.jobs:
            if a.budget_s is not None and result["batches"]:
                left = a.budget_s - (time.perf_counter() - t_start)
                if left < 2 * result["batches"][-1]["wall_s"]:
                    print(f"[concurrent_processes] {n} at once: skipped ({left:.0f} s left)")
                    continue
            b = batch(n, run_argv, root)
            result["device"] = result["device"] or _device(root / f"n{n}_0" / "log.txt")
            one = result["batches"][0]["wall_s"] if result["batches"] else b["wall_s"]
            b["overlap"] = n * one / b["wall_s"]  # processes' work done in the time of one
            result["batches"].append(b)
            a.out.parent.mkdir(parents=True, exist_ok=True)
            a.out.write_text(json.dumps(result, indent=1))
            print(f"[concurrent_processes] {n} at once: {b['wall_s']:.1f} s (each "
                  f"{min(b['process_wall_s']):.1f}-{max(b['process_wall_s']):.1f} s), "
                  f"overlap {b['overlap']:.2f} of {n}, exit codes {sorted(set(b['exit_codes']))}",
                  flush=True)
    finally:
        shutil.rmtree(root, ignore_errors=True)
    print(f"\n{result['device']}, {a.task} {a.preset} preset, {a.seeds} seeds, {a.env_steps} env steps "
          "per process\n\n| at once | wall (s) | per process (s) | overlap (N x wall(1) / "
          "wall(N)) |\n|---|---|---|---|")
    for b in result["batches"]:
        print(f"| {b['jobs']} | {b['wall_s']:.1f} | {min(b['process_wall_s']):.1f}-"
              f"{max(b['process_wall_s']):.1f} | {b['overlap']:.2f} |")
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main(sys.argv[1:])
