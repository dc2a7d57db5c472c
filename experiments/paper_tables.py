"""Accumulate the paper's comparison tables (1-10) from runs of ``python -m utility_jax.run``.

One call trains the SAC agent of one (task, setting) for N vmapped seeds, explains it, and runs
the requested methods one after the other with the same improvement budget (they share the agent).
As each method finishes, its per-seed final ground-truth returns, the agent's, the wall time of
every stage and the run's config are appended to ``<out>/<setting>_<task>.json``; methods already
in that file are skipped, so a table is filled over several device calls (each call retrains the
agent with the same seeds and records that agent's returns next to its methods), and a call cut
short keeps the methods it finished.

    # Table 1 + 2 + 3 cells of delayed ant (T=100), 3 seeds, paper-scale GPU preset:
    python experiments/paper_tables.py --task ant --setting delayed --seeds 3 \\
        --methods sac utility rice sil lir shaping-only constraint-only shaping-no-diff rice-constraint
    # Render every table found under results/paper as markdown (with the paper's numbers where
    # its text has them, from experiments/paper_numbers.py):
    python experiments/paper_tables.py --render
    # Add a device call's records (fetched to DIR/paper) to results/paper, then render:
    python experiments/paper_tables.py --merge DIR/paper
    # Records from before session 44: add every seed's explanation metrics (pi_hat's return,
    # the column "pi_hat (UTILITY's start)") from the call's run directories, then render:
    mkdir /tmp/runs && tar xzf DIR/runs.tgz -C /tmp/runs
    python experiments/paper_tables.py --add-explanations /tmp/runs

Settings: ``delayed`` (delay 20, T=100; Tables 1-3), ``dense`` (delay 0, T=100; Tables 6, 8, 9),
``delayed1000`` / ``dense1000`` (T=1000; Table 7). ``--agent-algo ppo`` / ``td3`` trains that
agent instead (Tables 4 and 5, delayed), recorded in ``<setting>_<task>_<algo>.json``. Table 10
is the wall time of each method's stage as a ratio to SAC continued's, from the same runs; where
the records carry the stages' ``stage_timing`` (since session 36), also the ratio per env step
of the chunks after the first, which leaves out the compile that dominates a short budget.

``--jobs N`` runs up to N methods at once, each in a process of its own, once the agent exists
(the explanation's methods once it exists too): their compiles, most of a short budget's wall
time, overlap. Those runs' wall times share the device, so Table 10 leaves them out.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import json
import shutil
import sys
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np

PAPER_OUT = Path("results/paper")
"""Where the paper tables' records are kept (``--out``'s default): runs at the defaults only."""
PROBE_OPTIONS = ("theta_lr", "critic_warmup_updates", "improve_init_alpha",
                 "hypergradient_baseline", "irl_iterations", "irl_objective", "irl_reward_lr",
                 "irl_reward_init_scale", "irl_alpha")
"""`utility_jax.run` options that a record keeps (None: the default). A record with one set is a
probe's, for a results folder of its own: `merge` refuses it into `PAPER_OUT`."""



def is_paper_out(out: Path) -> bool:
    """Whether ``out`` is the paper tables' folder (`PAPER_OUT`, from the working directory or
    from the repository's root)."""
    repo = Path(__file__).resolve().parents[1]
    return Path(out).resolve() in (PAPER_OUT.resolve(), (repo / PAPER_OUT).resolve())


SETTINGS = {"delayed": (20, 100), "dense": (0, 100), "delayed1000": (20, 1000),
            "dense1000": (0, 1000)}
"""setting -> (delay, episode length)."""

TABLES = {
    "Table 1 (delayed reward, T=100)": ("delayed", ["SAC continued", "UTILITY", "RICE", "SIL",
                                                    "LIR"]),
    "Table 2 (ablation, delayed)": ("delayed", ["UTILITY", "shaping only", "constraint only"]),
    "Table 3 (fidelity, delayed)": ("delayed", ["shaping only", "shaping without r - r_hat",
                                                "constraint only", "RICE+constraint"]),
    "Table 6 (dense reward, T=100)": ("dense", ["SAC continued", "UTILITY", "RICE", "SIL", "LIR"]),
    "Table 7 (delayed reward, T=1000)": ("delayed1000", ["SAC continued", "UTILITY", "RICE", "SIL",
                                                         "LIR"]),
    "Table 7 (dense reward, T=1000)": ("dense1000", ["SAC continued", "UTILITY", "RICE", "SIL",
                                                     "LIR"]),
    "Table 4 (PPO agent, delayed)": ("delayed:ppo", ["PPO continued", "UTILITY", "RICE", "SIL",
                                                     "LIR"]),
    "Table 5 (TD3 agent, delayed)": ("delayed:td3", ["TD3 continued", "UTILITY", "RICE", "SIL",
                                                     "LIR"]),
    "Table 8 (ablation, dense)": ("dense", ["UTILITY", "shaping only", "constraint only"]),
    "Table 9 (fidelity, dense)": ("dense", ["shaping only", "shaping without r - r_hat",
                                            "constraint only", "RICE+constraint"]),
}
"""Rendered tables: setting (``setting:algo`` for a PPO / TD3 agent) and method columns (the
agent's column is always first)."""

PI_HAT = "pi_hat (UTILITY's start)"
"""Column of the explanation's policy pi_hat, from which UTILITY and its variants start (they
have no access to the agent's parameters, DESIGN.md): its deterministic return on fresh episodes
of the explanation stage, per seed, from the records that carry ``explanation_per_seed`` (a
UTILITY variant's, since session 44, or added by ``--add-explanations``). Compared with the agent
by seed, not with SAC continued."""

PAPER_ROW_PREFIX = {"delayed1000": "delayed_", "dense1000": "dense_"}
"""Prefix of a task's row in the paper's Table 7, which holds two settings."""


ZERO_ACTION = "zero action (a = 0)"
"""Column of the zero-action yardstick (a = 0 every step, on the agent's evaluation episodes):
shown where a run recorded it; not a method, so it gets no comparison with the agent."""


def results_path(out: Path, setting: str, task: str, algo: str = "sac") -> Path:
    """The JSON file that accumulates one (setting, task) of a SAC agent, or of a PPO / TD3
    agent (``algo``; Tables 4-5)."""
    return out / (f"{setting}_{task}.json" if algo == "sac" else f"{setting}_{task}_{algo}.json")


def table_key(setting: str, algo: str = "sac") -> str:
    """The key of ``TABLES`` and `collect` for a setting and agent algorithm."""
    return setting if algo == "sac" else f"{setting}:{algo}"


def agent_column(key: str) -> str:
    """The agent's column label of a `table_key`, e.g. "SAC agent", "PPO agent"."""
    return f"{(key.split(':')[1] if ':' in key else 'sac').upper()} agent"


def done_methods(path: Path, agent_run: str | None = None) -> set[str]:
    """Method names (CLI names) already recorded in ``path``; with ``agent_run``, only those of
    runs started from that run's bundle (their ``agent_run``), since the bundle's own records of
    that run (`merge_bundle_records`) may be there too."""
    if not path.exists():
        return set()
    return {m for r in json.loads(path.read_text())["runs"]
            if agent_run is None or r.get("agent_run") == agent_run for m in r["methods"]}


def bundle_option(extra: list[str]) -> Path | None:
    """The ``--from-bundle FILE`` among the `utility_jax.run` options ``extra``, or None."""
    for i, a in enumerate(extra):
        if a == "--from-bundle" and i + 1 < len(extra):
            return Path(extra[i + 1])
        if a.startswith("--from-bundle="):
            return Path(a.split("=", 1)[1])
    return None


def setting_of(config: dict) -> str | None:
    """The paper setting (a key of `SETTINGS`) of a run's config, or None for another one."""
    return next((k for k, v in SETTINGS.items()
                 if v == (config["delay"], config["episode_length"])), None)


def bundle_cell(bundle: Path) -> tuple[str, str, int, str]:
    """(task, setting, seeds, agent algorithm) of the cell whose run made ``bundle``, for
    experiments/device/from_bundle.sh (a PPO or TD3 agent's probe goes to Table 4's or 5's
    results file). Raises BundleError when the bundle is unreadable or its run is of no paper
    setting (its records would fit no table)."""
    from utility_jax.portable import BundleError, read_bundle

    c = read_bundle(bundle)["config"]
    setting = setting_of(c)
    if setting is None:
        raise BundleError(f"{bundle} holds a run of delay {c['delay']} and episode length "
                          f"{c['episode_length']}, which is none of the paper settings "
                          f"({', '.join(SETTINGS)}): run it with `python -m utility_jax.run "
                          "--from-bundle` instead")
    return c["task"], setting, int(c["seeds"]), c.get("agent_algo", "sac")


def merge_bundle_records(bundle: Path, out: Path) -> int:
    """Append to ``out``'s results file of the bundle's cell the records of the bundle's run
    that it carries (``portable export --records``: e.g. its SAC continued, with which the runs
    started from the bundle are paired), skipping those already there. Returns how many were
    added."""
    from utility_jax.portable import read_bundle
    from utility_jax.report.metrics import write_json

    meta = read_bundle(bundle)
    c = meta["config"]
    setting = setting_of(c)
    if setting is None or not meta["records"]:
        print(f"[paper_tables] {bundle}: no records of a paper setting to add", flush=True)
        return 0
    algo = c.get("agent_algo", "sac")
    path = results_path(out, setting, c["task"], algo)
    out.mkdir(parents=True, exist_ok=True)
    with _locked(out):
        data = json.loads(path.read_text()) if path.exists() else {
            "task": c["task"], "setting": setting, "agent_algo": algo, "delay": c["delay"],
            "episode_length": c["episode_length"], "runs": []}
        have = {(r.get("run"), tuple(sorted(r["methods"]))) for r in data["runs"]}
        new = [r for r in meta["records"]
               if (r.get("run"), tuple(sorted(r["methods"]))) not in have]
        # Before the runs made from the bundle, so that `collect` shows those (the latest).
        data["runs"] = new + data["runs"]
        write_json(path, data)
    print(f"[paper_tables] {bundle} -> {path}: {len(new)} new of {len(meta['records'])} records "
          f"of run {meta['paper_run_id']}", flush=True)
    return len(new)


def run_cell(task: str, setting: str, methods: list[str], seeds: int, out: Path, preset: str,
             work: Path, extra: list[str], name: str | None = None,
             algo: str = "sac", jobs: int = 1, concurrent: int = 1) -> list[dict]:
    """Run the pipeline for the methods of (task, setting) not yet in ``out``; record each one.

    The methods run one at a time in the same run directory (the first call trains the agent,
    each later one resumes it and reuses the agent), and each method's record is appended to the
    results file as soon as that method is done: a call cut short (a device call's timeout)
    keeps every method it finished. Records of one run directory share its ``run`` id (the
    directory name and a random suffix, kept in the directory's ``paper_run_id``, so a later
    machine's run of the same ``name`` gets another), by which `collect` pairs each method with
    its run's SAC continued; so when ``methods`` holds ``sac`` and a new run starts, SAC
    continued runs in it first even if recorded before.

    ``name``: a fixed run directory name under ``work``; when that directory already holds an
    interrupted run (its ``config.json``), the run is continued with ``--resume`` instead of
    started again, so one cell can span several device calls on the same machine.

    ``algo``: the agent's algorithm (sac, ppo, td3); ``sac`` is then that algorithm continued.

    ``jobs`` > 1: up to that many methods run at once, each in a process of its own (see
    `_run_concurrently`). ``concurrent``: how many ran at once with this process's methods
    (recorded; set by `_run_concurrently` for the processes it starts)."""
    from utility_jax.pipeline import check_methods

    path = results_path(out, setting, task, algo)
    methods = check_methods(methods, algo)
    bundle = bundle_option(extra)
    agent_run = None
    if bundle is not None:
        from utility_jax.portable import BundleError, read_bundle

        try:
            agent_run = read_bundle(bundle)["paper_run_id"] or f"bundle:{bundle.name}"
        except BundleError as e:
            raise SystemExit(f"[paper_tables] {e}") from None
    todo = [m for m in methods if m not in done_methods(path, agent_run)]
    if not todo:
        print(f"[paper_tables] {path.name}: {', '.join(methods)} already recorded")
        return []
    name = name or f"{setting}_{task}_{time.strftime('%Y%m%d-%H%M%S')}"
    if "sac" in methods and "sac" not in todo and not (work / name / "config.json").exists():
        # A new run (a new agent): its methods are compared with its own SAC continued, so SAC
        # continued is run again, first, even though an earlier run recorded one.
        todo = ["sac", *todo]
    if jobs > 1:
        return _run_concurrently(task, setting, todo, seeds, out, preset, work, extra, name, algo,
                                 jobs)
    return [_run_method(task, setting, m, seeds, out, preset, work, extra, name, algo,
                        concurrent) for m in todo]


def _run_method(task: str, setting: str, method: str, seeds: int, out: Path, preset: str,
                work: Path, extra: list[str], name: str, algo: str = "sac",
                concurrent: int = 1) -> dict:
    """Run one method in the run directory ``work/name`` (started, or resumed when it exists)
    and append its record to the results file of (setting, task, algo)."""
    from utility_jax import run
    from utility_jax.pipeline import method_label
    from utility_jax.report.metrics import git_commit, write_json

    path = results_path(out, setting, task, algo)
    delay, T = SETTINGS[setting]
    argv = ["--task", task, "--delay", str(delay), "--episode-length", str(T), "--preset", preset,
            "--seeds", str(seeds), "--out", str(work), "--name", name, "--methods", method,
            *(["--agent-algo", algo] if algo != "sac" else []), *extra]
    if (work / name / "config.json").exists():
        # Continue the interrupted run: its saved config fixes task, seeds, preset and budgets.
        argv = ["--resume", str(work / name), "--methods", method,
                *[a for a in extra if a.startswith("--no-")]]
    print(f"[paper_tables] python -m utility_jax.run {' '.join(argv)}", flush=True)
    t = time.perf_counter()
    run_dir = run.main(argv)
    run_id = _run_id(run_dir, name)
    rep = json.loads((run_dir / "report.json").read_text())
    cfg = json.loads((run_dir / "config.json").read_text())
    per_seed = rep["final_returns_per_seed"]
    ev_path = run_dir / "agent" / "evaluation.json"
    ev = json.loads(ev_path.read_text()) if ev_path.exists() else {}
    record = {
        "commit": git_commit(), "command": "python -m utility_jax.run " + " ".join(argv),
        # The run's own seed count: a resumed run keeps its config's, whatever --seeds says.
        "run": run_id, "device": rep.get("device"),
        "seeds": len(per_seed[rep["agent_label"]]),
        "preset": cfg["preset"],
        # --theta-lr, --critic-warmup-updates, --improve-init-alpha, --irl-iterations,
        # --irl-objective of the run (None: the default); such runs go to results folders of
        # their own (experiments/device/theta_lr.sh, ..., irl_budget.sh), not to the paper tables.
        **{k: cfg.get(k) for k in PROBE_OPTIONS},
        "wall_s": time.perf_counter() - t, "agent_algo": rep["agent_algo"],
        "agent": per_seed[rep["agent_label"]],
        # The zero-action policy on the agent's evaluation episodes (a yardstick, not a method).
        "zero_action": ev.get("zero_action", {}).get("per_seed_eval_return"),
        "agent_eval_length": ev.get("per_seed_eval_length"),
        "methods": {method: {"label": method_label(method, rep["agent_algo"]),
                             "final_per_seed": per_seed[rep["method_labels"][method]],
                             "wall_s": rep["stage_wall_s"].get(method),
                             "curve": rep.get("curves", {}).get(rep["method_labels"][method])}},
        # The run whose agent (and explanations) this one used, when started from its bundle
        # (`--from-bundle`): `collect` pairs the record with that run's SAC continued.
        **({"agent_run": fb.get("paper_run_id") or f"bundle:{Path(fb['file']).name}"}
           if (fb := cfg.get("from_bundle")) else {}),
        "stage_wall_s": rep["stage_wall_s"], "improve_env_steps": rep["improve_env_steps"],
        "baseline_env_steps": rep["baseline_env_steps"], "method_budgets": rep["method_budgets"],
        "explanation": rep.get("explanation", {}), "agent_config": cfg["agent"],
        # {metric: [per seed]} of the explanation (UTILITY's variants; {} for the others).
        "explanation_per_seed": rep.get("explanation_per_seed", {}),
        # Each stage's split of init, first chunk (with its compile) and steady chunks.
        "stage_timing": rep.get("stage_timing", {}),
        # Methods that ran at once on the device (1: alone); Table 10 compares only lone runs.
        "concurrent": concurrent,
    }
    out.mkdir(parents=True, exist_ok=True)
    with _locked(out):  # methods running at once append to the same file
        data = json.loads(path.read_text()) if path.exists() else {
            "task": task, "setting": setting, "agent_algo": algo, "delay": delay,
            "episode_length": T, "runs": []}
        data["runs"].append(record)
        write_json(path, data)  # whole: a kill mid-write leaves the old file
    print(f"[paper_tables] wrote {method} to {path}", flush=True)
    return record


def _run_id(run_dir: Path, name: str) -> str:
    """The run directory's ``paper_run_id`` (one per run, unique across machines), written on
    first use."""
    id_file = run_dir / "paper_run_id"
    if not id_file.exists():
        id_file.write_text(f"{name}-{uuid.uuid4().hex[:8]}")
    return id_file.read_text()


@contextlib.contextmanager
def _locked(directory: Path):
    """An exclusive lock on ``directory`` (POSIX ``flock``), held for the ``with`` block."""
    import fcntl
    import os

    fd = os.open(directory, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # releases the lock


def agent_ready(run_dir: Path) -> bool:
    """Whether the run's agent is trained and evaluated (its ``evaluation.json`` is written
    after the agent's last chunk)."""
    return (run_dir / "agent" / "evaluation.json").exists()


def explanation_ready(run_dir: Path) -> bool:
    """Whether every seed's explanation of the run is on disk, complete (its explanation.json
    and its state checkpoint, which is saved after it)."""
    from utility_jax.checkpoint import latest_checkpoint
    from utility_jax.explain.stage import STATE_DIR

    try:
        cfg = json.loads((run_dir / "config.json").read_text())
    except (OSError, ValueError):
        return False
    dirs = [run_dir / "explain" / f"seed{cfg.get('seed', 0) + i}" for i in range(cfg["seeds"])]
    return all((d / "explanation.json").exists() and latest_checkpoint(d / STATE_DIR) is not None
               for d in dirs)


def make_lane(run_dir: Path, lane: Path) -> None:
    """A run directory ``lane`` for one method of the run ``run_dir``, sharing its agent and its
    explanation: the agent's small files are copied and its checkpoint directories linked (they
    are only read), ``explain/`` is linked (written once, by the first UTILITY variant, and only
    read after), and ``config.json`` and ``paper_run_id`` are copied, so the lane resumes as the
    same run. ``config.json`` is copied last: a lane without it is made again."""
    if (lane / "config.json").exists():
        return
    shutil.rmtree(lane, ignore_errors=True)
    (lane / "agent").mkdir(parents=True)
    for f in (run_dir / "agent").iterdir():
        if f.is_dir():
            (lane / "agent" / f.name).symlink_to(f.resolve(), target_is_directory=True)
        else:
            shutil.copy2(f, lane / "agent" / f.name)
    (run_dir / "explain").mkdir(exist_ok=True)
    (lane / "explain").symlink_to((run_dir / "explain").resolve(), target_is_directory=True)
    shutil.copy2(run_dir / "paper_run_id", lane / "paper_run_id")
    shutil.copy2(run_dir / "config.json", lane / "config.json")


def _spawn(cmd: list[str], log: Path | None, env: dict):
    """Start one method's process (``subprocess.Popen``), its output appended to ``log``, or
    going to this process's own when ``log`` is None."""
    import subprocess

    if log is None:
        return subprocess.Popen(cmd, env=env)
    with open(log, "a") as fh:
        return subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, env=env)


def _run_concurrently(task: str, setting: str, todo: list[str], seeds: int, out: Path,
                      preset: str, work: Path, extra: list[str], name: str, algo: str,
                      jobs: int) -> list[dict]:
    """Run ``todo`` with up to ``jobs`` methods at once on the device, each method in a process
    of its own (``paper_tables.py`` again, for that one method), so that their compiles, which
    dominate a short budget, overlap.

    Until the run's agent exists, the first method runs alone in ``work/name`` (it trains the
    agent, then goes on with its own method there); once the agent exists, each other method
    runs in its own lane ``work/name+<method>`` (`make_lane`), with its output in
    ``work/name+<method>.log``. A UTILITY variant (or RICE+constraint) waits
    for the explanation, which the first of them computes while the methods that need none run.
    The processes allocate device memory as they need it (``XLA_PYTHON_CLIENT_PREALLOCATE=false``
    unless set). Their records carry ``concurrent``, the number run at once, and Table 10 leaves
    them out (their wall times share the device). A call cut short keeps each method finished,
    and the next call resumes the lanes. Raises SystemExit naming the methods that failed."""
    import os

    from utility_jax.pipeline import UTILITY_VARIANTS

    run_dir = work / name
    path = results_path(out, setting, task, algo)
    n = min(jobs, len(todo))

    def command(method: str, run_name: str, concurrent: int) -> list[str]:
        return [sys.executable, str(Path(__file__).resolve()), "--task", task, "--setting",
                setting, "--seeds", str(seeds), "--agent-algo", algo, "--preset", preset,
                "--out", str(out), "--work", str(work), "--keep", "--name", run_name,
                "--methods", method, "--concurrent", str(concurrent), "--", *extra]

    env = {**os.environ}
    env.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
    pending = list(todo)
    running: dict[str, tuple[Any, float, Path | None]] = {}
    failed: list[str] = []
    explainer: str | None = None
    if not agent_ready(run_dir):
        # The first method trains the agent in the run directory itself, its output this
        # process's; the others start once the agent exists, while it goes on with its method.
        first = pending.pop(0)
        print(f"[paper_tables] {first}: alone, until the agent exists", flush=True)
        running[first] = (_spawn(command(first, name, n), None, env), time.perf_counter(), None)
        explainer = first if first in UTILITY_VARIANTS else None
    run_id: str | None = None
    try:
        while pending or running:
            if run_id is None and agent_ready(run_dir):
                run_id = _run_id(run_dir, name)  # written before any lane copies it
            for m in list(pending) if run_id is not None else []:
                if len(running) >= n:
                    break
                if m in UTILITY_VARIANTS and not explanation_ready(run_dir):
                    if explainer in running:
                        continue  # wait for the explanation the explainer is computing
                    explainer = m
                lane = work / f"{name}+{m}"
                make_lane(run_dir, lane)
                log = work / f"{lane.name}.log"
                proc = _spawn(command(m, lane.name, n), log, env)
                running[m] = (proc, time.perf_counter(), log)
                pending.remove(m)
                print(f"[paper_tables] {m}: started in {lane} (log {log})", flush=True)
            for m, (proc, t0, log) in list(running.items()):
                if proc.poll() is None:
                    continue
                del running[m]
                print(f"[paper_tables] {m}: exit {proc.returncode} after "
                      f"{time.perf_counter() - t0:.0f} s" + ("; its log ends:" if log else ""),
                      flush=True)
                if log is not None:
                    tail = log.read_text().splitlines()[-(3 if proc.returncode == 0 else 40):]
                    print("\n".join("    " + ln for ln in tail), flush=True)
                if proc.returncode != 0:
                    failed.append(m)
                    if run_id is None:  # no agent: no other method can run
                        raise SystemExit(f"[paper_tables] failed: {m} (its output is above), "
                                         "before the agent was trained")
            if run_id is None and not running:
                raise SystemExit(f"[paper_tables] the agent of {run_dir} was not trained "
                                 f"(no agent/evaluation.json); {', '.join(pending)} not run")
            time.sleep(1.0)
    finally:
        for proc, _, _ in running.values():
            proc.terminate()
    if failed:
        raise SystemExit(f"[paper_tables] failed: {', '.join(failed)} (logs under {work})")
    runs = json.loads(path.read_text())["runs"] if path.exists() else []
    return [r for r in runs if r.get("run") == run_id and set(r["methods"]) & set(todo)]


HEADER_KEYS = ("task", "setting", "agent_algo", "delay", "episode_length")
"""The fields of a results file that every record in it shares (checked by `merge`)."""


def merge(sources: list[Path], out: Path) -> dict[str, int]:
    """Append to ``out``'s results files the records of other results files (a device call's
    ``paper/`` folder, fetched to the dev machine): each source is a results file or a folder of
    them. A record already in ``out`` (the same ``run`` id and methods) is skipped, so merging
    the same call twice adds nothing. Returns the number of records added per file name.

    Raises SystemExit, naming both files, when a source's task, setting, agent algorithm, delay
    or episode length differs from those of the file it would go into. A file written before
    one of those header fields existed takes it from its records when they all agree on it."""
    from utility_jax.report.metrics import write_json

    out.mkdir(parents=True, exist_ok=True)
    files = [f for s in sources for f in (sorted(s.glob("*.json")) if s.is_dir() else [s])]
    added: dict[str, int] = {}
    for f in files:
        try:
            src = json.loads(f.read_text())
        except (OSError, ValueError) as e:
            raise SystemExit(f"[paper_tables] cannot read {f}: {e}") from e
        if not isinstance(src, dict) or "runs" not in src or "task" not in src:
            continue  # not a results file (e.g. a figure's curves)
        dest = out / f.name
        with _locked(out):
            data = json.loads(dest.read_text()) if dest.exists() else {
                **{k: src.get(k) for k in HEADER_KEYS}, "runs": []}
            for k in HEADER_KEYS:  # a file from before the key existed: its records say it
                values = {r.get(k) for r in data["runs"]}
                if k not in data and len(values) == 1 and None not in values:
                    data[k] = values.pop()
            diff = [k for k in HEADER_KEYS if src.get(k) != data.get(k)]
            if diff:
                raise SystemExit(f"[paper_tables] {f} and {dest} differ in {', '.join(diff)}: "
                                 "not merged (results of another cell?)")
            probes = sorted({k for r in src["runs"] for k in PROBE_OPTIONS
                             if r.get(k) is not None})
            if probes and is_paper_out(out):
                raise SystemExit(f"[paper_tables] {f} holds runs with {', '.join(probes)} set, "
                                 f"which the paper tables ({PAPER_OUT}) keep at their defaults: "
                                 "merge it into a folder of its own (--out results/PROBE)")
            have = {(r.get("run"), tuple(sorted(r["methods"]))) for r in data["runs"]}
            new = [r for r in src["runs"]
                   if (r.get("run"), tuple(sorted(r["methods"]))) not in have]
            if new:
                data["runs"] += new
                write_json(dest, data)
        added[f.name] = len(new)
        print(f"[paper_tables] {f} -> {dest}: {len(new)} new of {len(src['runs'])} records",
              flush=True)
    return added


def add_explanations(out: Path, run_roots: list[Path]) -> int:
    """Fill ``explanation_per_seed`` of the UTILITY-variant records under ``out`` that lack it
    (recorded before session 44) from the run directories under ``run_roots`` (e.g. a device
    call's runs.tgz, unpacked): the directory whose ``paper_run_id`` is the record's ``run`` id,
    with ``explain/seed<i>/explanation.json`` for each of the record's seeds. Records whose run is
    not found are left as they are. Returns the number of records filled."""
    from utility_jax.pipeline import UTILITY_VARIANTS, per_seed_metrics
    from utility_jax.report.metrics import write_json

    found: dict[str, dict] = {}  # run id -> {metric: [per seed]}
    for root in run_roots:
        for id_file in sorted(Path(root).rglob("paper_run_id")):
            files = sorted((id_file.parent / "explain").glob("seed*/explanation.json"),
                           key=lambda f: int(f.parent.name[len("seed"):]))
            run_id = id_file.read_text().strip()
            if files and run_id not in found:
                found[run_id] = per_seed_metrics(
                    [json.loads(f.read_text()).get("metrics", {}) for f in files])
    filled = 0
    for f in sorted(out.glob("*_*.json")):
        data = json.loads(f.read_text())
        changed = False
        for r in data.get("runs", []) if isinstance(data, dict) else []:
            per_seed = found.get(r.get("run"))
            if (r.get("explanation_per_seed") or not per_seed
                    or not any(m in UTILITY_VARIANTS for m in r["methods"])
                    or len(next(iter(per_seed.values()))) != r["seeds"]):
                continue
            r["explanation_per_seed"] = per_seed
            changed, filled = True, filled + 1
        if changed:
            with _locked(out):
                write_json(f, data)
    print(f"[paper_tables] explanation_per_seed added to {filled} records under {out}", flush=True)
    return filled


LONE_KEYS = ("wall_s", "sac_wall_s", "steady_s", "sac_steady_s", "seeds", "commit", "device")
"""The fields of a lone run's cell that Table 10 keeps when a later run of the method ran with
others at once (`collect`'s ``lone``)."""


def collect(out: Path) -> dict:
    """{table_key: {task: {label: {"final": [...], "agent": [...], "wall_s": float,
    "continued": [...] | None, "steady_s": float | None, ...}}}} from every results file under
    ``out`` (``sac_wall_s`` and ``sac_steady_s``: the same run's SAC continued, or the PPO / TD3
    agent's algorithm continued; `table_key`: the setting, with ``:ppo`` / ``:td3`` for those).
    ``lone``: for a cell whose run shared the GPU with other methods, the `LONE_KEYS` of the
    latest earlier run of the method that did not (None if there is none).

    A method is compared with the agent (and SAC continued) of its own run: the records that
    share a ``run`` id (one per method, see `run_cell`), or, for records from before that
    field, the record itself. The agent's column ("SAC agent", ...) holds the agent of the last run
    recorded for that task."""
    table: dict = {}
    for f in sorted(out.glob("*_*.json")):
        d = json.loads(f.read_text())
        if "runs" not in d:
            continue
        key = table_key(d["setting"], d.get("agent_algo", "sac"))
        cells = table.setdefault(key, {}).setdefault(d["task"], {})
        run_sac = {r["run"]: r for r in d["runs"] if r.get("run") and "sac" in r["methods"]}
        for r in d["runs"]:
            sac_rec = r if "sac" in r["methods"] else run_sac.get(
                r.get("agent_run") or r.get("run"), {})
            cont = sac_rec.get("methods", {}).get("sac", {}).get("final_per_seed")
            sac_wall = sac_rec.get("stage_wall_s", {}).get("sac")
            sac_steady = _steady_s(sac_rec, "sac")
            sac_alone = sac_rec.get("concurrent", 1) == 1
            cells[agent_column(key)] = {"final": r["agent"], "agent": r["agent"]}  # the latest
            if r.get("zero_action"):  # the yardstick, on the same evaluation episodes
                cells[ZERO_ACTION] = {"final": r["zero_action"], "agent": r["agent"]}
            pi_hat = (r.get("explanation_per_seed") or {}).get("pi_hat_return")
            if pi_hat:
                cells[PI_HAT] = {"final": pi_hat, "agent": r["agent"], "run": r.get("run")}
            for m, v in r["methods"].items():
                cell = {"final": v["final_per_seed"], "agent": r["agent"],
                        "continued": cont, "wall_s": v["wall_s"],
                        "sac_wall_s": sac_wall, "steady_s": _steady_s(r, m),
                        "sac_steady_s": sac_steady,
                        # Wall times mean something only for lone runs (Table 10).
                        "alone": sac_alone and r.get("concurrent", 1) == 1,
                        "seeds": len(v["final_per_seed"]), "commit": r["commit"],
                        "device": r["device"], "command": r["command"]}
                # Table 10 keeps the timing of the latest lone run of the method when a later
                # one ran with others at once (its wall time is shared, not the method's).
                prev = cells.get(v["label"], {})
                if cell["alone"]:
                    cell["lone"] = None
                elif prev.get("alone"):
                    cell["lone"] = {k: prev[k] for k in LONE_KEYS}
                else:
                    cell["lone"] = prev.get("lone")
                cells[v["label"]] = cell
        if PI_HAT in cells and d["runs"] and cells[PI_HAT]["run"] != d["runs"][-1].get("run"):
            del cells[PI_HAT]  # an older run's pi_hat: not the agent in the agent's column
    return table


def _steady_s(record: dict, method: str) -> float | None:
    """Seconds per env step of ``method``'s chunks after its first (compile excluded), where the
    record has it (records from before session 36 do not)."""
    return (record.get("stage_timing", {}).get(method) or {}).get("steady_s_per_env_step")


def cell_text(v: dict, *, is_agent: bool = False) -> str:
    """One table cell: mean ± std [95% bootstrap CI] of the per-seed final returns and, for a
    method, its paired difference from the agent (and from SAC continued) with the CI of that
    difference, plus the relative improvement over the agent when it means something.

    The percentage is left out when the agent's mean is within one std of 0 (a weak agent): a
    ratio to a number that is zero within noise is not a measurement (session 8's GPU agent,
    -2.1 ± 4.1, turned a -20 difference into -956%)."""
    from utility_jax.report.stats import summarise_cell

    s = summarise_cell(v["final"], v["agent"], v.get("continued"))
    lo, hi = s["ci95"]
    txt = f"{s['mean']:.1f} ± {s['std']:.1f} [{lo:.1f}, {hi:.1f}]"
    if is_agent:
        return txt
    va = s["vs_agent"]
    txt += f"<br>{va['mean_diff']:+.1f} [{va['ci'][0]:+.1f}, {va['ci'][1]:+.1f}] vs agent"
    a_std = float(np.std(v["agent"], ddof=1)) if len(v["agent"]) > 1 else 0.0
    if va["rel_pct"] is not None and abs(va["reference_mean"]) > a_std:
        txt += f" ({va['rel_pct']:+.0f}%)"
    vc = s["vs_continued"]
    if vc is not None and v.get("continued") != v["final"]:
        txt += f"<br>{vc['mean_diff']:+.1f} [{vc['ci'][0]:+.1f}, {vc['ci'][1]:+.1f}] vs continued"
    return txt


@functools.cache
def _paper_numbers():
    """``experiments/paper_numbers.py`` (the paper's transcribed cells) as a module."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "paper_numbers", Path(__file__).resolve().parent / "paper_numbers.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def paper_row(title: str, setting: str, task: str, cols: list[str]) -> list[str] | None:
    """The paper's cells of ``task`` in the table ``title`` for our columns ``cols`` ("mean ± std"
    and, for a method, its change over the paper's SAC agent in percent; "—" where the paper has no
    such column, e.g. SAC continued), or None when the paper's text has no numbers for that row."""
    pn = _paper_numbers()
    name = title.split(" (")[0]  # "Table 3"
    t = pn.paper_table(name)
    row = PAPER_ROW_PREFIX.get(setting, "") + task
    if t["values"] is None or row not in t["values"]:
        return None
    cells, ref = t["values"][row], t["reference_column"]
    rel = pn.relative_improvement_over_sac(name)[row]
    out = []
    for c in cols:
        key = ref if c.endswith(" agent") else c
        if key not in cells:
            out.append("—")
            continue
        m, sd = cells[key]
        txt = f"{m:.2f} ± {sd:.2f}"
        if key != ref and rel.get(key) is not None:
            txt += f"<br>{rel[key]:+.0f}% vs its agent"
        out.append(txt)
    return out


def start_table(out: Path) -> list[str]:
    """Markdown lines of a table (not one of the paper's) of where UTILITY's variants start:
    per results file, the latest run with per-seed explanation numbers, its agent, pi_hat, and
    each UTILITY variant's seed-mean return at its first evaluation (after one improvement
    chunk; the env steps are in the header) and at the end. [] when no run has pi_hat's return.
    """
    from utility_jax.pipeline import METHOD_LABELS, UTILITY_VARIANTS

    rows, first_steps = [], set()
    for f in sorted(out.glob("*_*.json")):
        d = json.loads(f.read_text())
        runs = d.get("runs", []) if isinstance(d, dict) else []
        with_pi = [r for r in runs if (r.get("explanation_per_seed") or {}).get("pi_hat_return")]
        if not with_pi:
            continue
        run_id = with_pi[-1].get("run")
        recs = [r for r in runs if r.get("run") == run_id]
        cells = {}
        for r in recs:
            for m, v in r["methods"].items():
                curve = v.get("curve") or {}
                if m not in UTILITY_VARIANTS or not curve.get("eval_per_seed"):
                    continue
                first = float(np.mean([c[0] for c in curve["eval_per_seed"]]))
                first_steps.add(int(curve["env_steps"][0]))
                cells[METHOD_LABELS[m]] = f"{first:.1f} → {np.mean(v['final_per_seed']):.1f}"
        pi_hat = with_pi[-1]["explanation_per_seed"]["pi_hat_return"]
        name = f"{d['setting']} {d['task']}" + (f" ({d['agent_algo']})"
                                                 if d.get("agent_algo", "sac") != "sac" else "")
        rows.append((name, float(np.mean(with_pi[-1]["agent"])), float(np.mean(pi_hat)), cells))
    if not rows:
        return []
    cols = [METHOD_LABELS[m] for m in UTILITY_VARIANTS if any(METHOD_LABELS[m] in r[3]
                                                                for r in rows)]
    steps = ", ".join(f"{s:,}" for s in sorted(first_steps))
    lines = [f"### Where UTILITY's variants start (not a paper table; seed means: first "
             f"evaluation, after {steps} env steps → final)", "",
             "| setting, task | agent | pi_hat | " + " | ".join(cols) + " |",
             "|---" * (len(cols) + 3) + "|"]
    lines += [f"| {n} | {a:.1f} | {p:.1f} | " + " | ".join(c.get(k, "—") for k in cols) + " |"
              for n, a, p, c in rows]
    return lines + [""]


STEP_COST_GLOBS = ("results/bench/improve_step_cost*.json",
                   "results/gpu_*/improve_step_cost*.json")
"""Where `benchmarks/improve_step_cost.py` records are kept (relative to the repository root);
`render` of ``PAPER_OUT`` adds them as Table 10's steady costs."""

STEP_COST_METHODS = (("utility", "UTILITY"), ("rice", "RICE"), ("sil", "SIL"), ("lir", "LIR"))
"""The methods of a step-cost record rendered, in order, beside SAC continued (the reference)."""


def step_cost_table(paths: list[Path]) -> list[str]:
    """Markdown lines of Table 10's steady costs from `benchmarks/improve_step_cost.py` records
    (each method alone on the device, compile excluded): per record, each method's median chunk
    time per env step as a ratio to SAC continued's in the same program, and RICE's explanation
    (its init, compiled) in SAC continued's chunks. Records from before the per-method table
    carry UTILITY's ratio only; a partial record says how many chunks it timed. [] for none."""
    rows = []
    for f in sorted(paths):
        d = json.loads(Path(f).read_text())
        if "task" not in d:
            continue
        per = d.get("methods") or {}
        cells = {}
        for m, label in STEP_COST_METHODS:
            r = per.get(m) or {}
            ratio = r.get("steady_ratio_vs_sac_continued")
            if ratio is None and m == "utility":
                ratio = d.get("steady_ratio_utility_vs_sac_continued")
            if ratio is not None:
                cells[label] = f"{ratio:.2f}x"
        if not cells:
            continue
        rice, sac = per.get("rice") or {}, per.get("sac") or {}
        expl = "—"
        if rice.get("init_s") and sac.get("chunk_median_s"):
            expl = (f"{rice['init_s']:.1f} s ({rice['init_s'] / sac['chunk_median_s']:.1f} "
                    "SAC chunks)")
        done, want = d.get("timed_chunks_done"), d.get("timed_chunks")
        chunks = f"{done if done is not None else want} of {want}"
        if d.get("partial"):
            chunks += " (partial)"
        rows.append((d["task"], str(d.get("device", "?")), d.get("seeds"),
                     str(d.get("commit", "?")), chunks, cells, expl,
                     "/".join(Path(f).parts[-2:])))
    if not rows:
        return []
    cols = [label for _, label in STEP_COST_METHODS if any(label in r[5] for r in rows)]
    lines = ["### Table 10, steady cost per env step (`benchmarks/improve_step_cost.py`: each "
             "method's median chunk / SAC continued's in the same program, every method alone "
             "on the device, compile excluded; delay 20, T = 100, gpu preset)", "",
             "| task | device | seeds | commit | timed chunks | " + " | ".join(cols)
             + " | RICE's explanation (init) | record |", "|---" * (len(cols) + 7) + "|"]
    for task, dev, seeds, commit, chunks, cells, expl, name in rows:
        lines.append(f"| {task} | {dev} | {seeds} | {commit} | {chunks} | "
                     + " | ".join(cells.get(c, "—") for c in cols) + f" | {expl} | {name} |")
    return lines + [""]


def step_cost_paths(root: Path | None = None) -> list[Path]:
    """Every step-cost record under ``root`` (default: the repository's root;
    `STEP_COST_GLOBS`)."""
    root = Path(__file__).resolve().parents[1] if root is None else Path(root)
    return sorted({q for g in STEP_COST_GLOBS for q in root.glob(g)})


def render(out: Path, step_costs: list[Path] | None = None) -> str:
    """Markdown of every table with data under ``out`` (each cell: see `cell_text`; every method
    is compared with the agent and SAC continued of its own run, paired by seed). Under each of
    our rows, the paper's row of the same task where its text has one (`paper_row`; it used gym
    MuJoCo, so compare its changes over its agent, not absolute returns). ``step_costs``:
    `benchmarks/improve_step_cost.py` records rendered after Table 10 (`step_cost_table`)."""
    from utility_jax.pipeline import METHOD_LABELS, UTILITY_VARIANTS

    utility_columns = {METHOD_LABELS[m] for m in UTILITY_VARIANTS}
    data = collect(out)
    lines: list[str] = []
    for title, (setting, cols) in TABLES.items():
        cells = data.get(setting, {})
        if not cells:
            continue
        has_zero = any(ZERO_ACTION in row for row in cells.values())
        has_pi_hat = (any(PI_HAT in row for row in cells.values())
                      and any(c in utility_columns for c in cols))
        agent_col = agent_column(setting)
        cols = ([agent_col] + ([ZERO_ACTION] if has_zero else [])
                + ([PI_HAT] if has_pi_hat else []) + cols)
        lines += [f"### {title}", "", "| task | " + " | ".join(cols) + " |",
                  "|---" * (len(cols) + 1) + "|"]
        has_paper = False
        for task, row in sorted(cells.items()):
            out_cells = []
            for c in cols:
                v = row.get(c)
                if v is None:
                    out_cells.append("—")
                    continue
                out_cells.append(cell_text(v, is_agent=c in (agent_col, ZERO_ACTION)))
            lines.append(f"| {task} | " + " | ".join(out_cells) + " |")
            paper = paper_row(title, setting, task, cols)
            if paper is not None:
                lines.append(f"| *paper*, {task} | " + " | ".join(paper) + " |")
                has_paper = True
        if not has_paper:
            lines += ["", "The paper's text has no numbers for these rows "
                      "(`experiments/paper_numbers.py`)."]
        if has_pi_hat:
            lines += ["", f"{PI_HAT}: the explanation's policy, where UTILITY and its variants",
                      "start; deterministic, on fresh episodes of the explanation stage."]
        lines.append("")
    # Table 10: wall time of each method's stage relative to SAC continued (same runs), and the
    # same ratio per env step of the chunks after the first (compile excluded) where recorded.
    rows = []
    for setting, tasks in data.items():
        for task, row in sorted(tasks.items()):
            ratios = {}
            for c, v in row.items():
                if not (v.get("wall_s") and v.get("sac_wall_s")):
                    continue
                note = ""
                if not v.get("alone", True):
                    if not v.get("lone"):
                        ratios[c] = "— (run with others at once)"
                        continue
                    # The latest run's methods shared the GPU: an earlier lone run's timing.
                    v = v["lone"]
                    note = f" ({v['seeds']} seeds, commit {v['commit']}: an earlier lone run)"
                ratios[c] = f"{v['wall_s'] / v['sac_wall_s']:.2f}x"
                if v.get("steady_s") and v.get("sac_steady_s"):
                    ratios[c] += f" (steady {v['steady_s'] / v['sac_steady_s']:.2f}x)"
                ratios[c] += note
            if ratios:
                rows.append((f"{setting} {task}", ratios))
    if rows:
        cols = sorted({c for _, r in rows for c in r})
        lines += ["### Table 10 (wall time of each method's stage / SAC continued's, or PPO / "
                  "TD3 continued's for those agents, same env steps; steady: per env step after "
                  "the first chunk, compile excluded)", "",
                  "| setting, task | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
        lines += [f"| {n} | " + " | ".join(r.get(c, "—") for c in cols) + " |" for n, r in rows]
        lines.append("")
    lines += step_cost_table(step_costs or [])
    lines += start_table(out)
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    """Command-line entry (see the module docstring)."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--task", nargs="+", default=["ant"])
    p.add_argument("--setting", choices=sorted(SETTINGS), default="delayed")
    p.add_argument("--methods", nargs="+", default=["sac", "utility", "rice", "sil", "lir"])
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--agent-algo", choices=["sac", "ppo", "td3"], default="sac",
                   help="the agent's algorithm (ppo / td3: Tables 4-5)")
    p.add_argument("--preset", default="auto")
    p.add_argument("--out", type=Path, default=Path("results/paper"))
    p.add_argument("--work", type=Path, default=Path("runs/paper"),
                   help="parent of the run directories (deleted after a cell unless --keep)")
    p.add_argument("--keep", action="store_true", help="keep the run directories")
    p.add_argument("--name", default=None,
                   help="fixed run directory name under --work (one task): an interrupted run of "
                        "that name is resumed instead of restarted")
    p.add_argument("--jobs", type=int, default=1,
                   help="methods run at once, each in a process of its own, once the agent exists "
                        "(their compiles overlap; Table 10 leaves such runs out)")
    p.add_argument("--concurrent", type=int, default=1, help=argparse.SUPPRESS)  # set by --jobs
    p.add_argument("--render", action="store_true", help="print the tables found under --out")
    p.add_argument("--merge", nargs="+", type=Path, default=None, metavar="SRC",
                   help="append the records of these results files (or folders of them, e.g. a "
                        "device call's paper/) to those under --out, skipping ones already there, "
                        "then render")
    p.add_argument("--add-explanations", nargs="+", type=Path, default=None, metavar="RUNS",
                   help="fill the per-seed explanation metrics (pi_hat's return, ...) of records "
                        "from before they were recorded, from these folders of run directories "
                        "(e.g. an unpacked runs.tgz), then render")
    p.add_argument("--bundle-records", type=Path, default=None, metavar="BUNDLE",
                   help="add to --out the records that a bundle (`python -m utility_jax.portable "
                        "export --records`) carries of its run, e.g. its SAC continued, with "
                        "which the runs from the bundle (`-- --from-bundle BUNDLE`) are "
                        "compared, then render")
    p.add_argument("extra", nargs="*", help="more `utility_jax.run` options, after --; with "
                   "`--from-bundle BUNDLE` the methods start from that bundle's explanations "
                   "(no agent is trained; the task, setting, seeds and preset must be its run's)")
    a = p.parse_args(argv)
    if a.jobs < 1:
        p.error("--jobs must be >= 1")
    if a.bundle_records:
        from utility_jax.portable import BundleError

        try:
            merge_bundle_records(a.bundle_records, a.out)
        except BundleError as e:
            raise SystemExit(f"[paper_tables] {e}") from None
    if a.merge:
        merge(a.merge, a.out)
    if a.add_explanations:
        add_explanations(a.out, a.add_explanations)
    if a.render or a.merge or a.add_explanations or a.bundle_records:
        md = render(a.out, step_cost_paths() if is_paper_out(a.out) else None)
        print(md)
        (a.out / "tables.md").write_text(md)
        return
    flags = {"--" + k.replace("_", "-") for k in PROBE_OPTIONS}
    given = sorted({x.split("=")[0] for x in a.extra} & flags)
    if given and is_paper_out(a.out):
        p.error(f"{', '.join(given)} makes a probe, not a paper-table run: give it a results "
                "folder of its own (--out results/PROBE)")
    for task in a.task:
        run_cell(task, a.setting, a.methods, a.seeds, a.out, a.preset, a.work, a.extra,
                 name=a.name if len(a.task) == 1 else None, algo=a.agent_algo, jobs=a.jobs,
                 concurrent=a.concurrent)
        if not a.keep:
            shutil.rmtree(a.work, ignore_errors=True)


if __name__ == "__main__":
    main(sys.argv[1:])
