"""Import a script of ``experiments/`` or ``benchmarks/`` as a module (``from experiment_scripts
import load_experiment, load_benchmark``; neither folder is a package)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
EXPERIMENTS = ROOT / "experiments"


def _load(path: Path):
    spec = importlib.util.spec_from_file_location(path.stem, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def load_experiment(name: str):
    """The script ``experiments/<name>.py`` as a freshly executed module."""
    return _load(EXPERIMENTS / f"{name}.py")


def load_benchmark(name: str):
    """The script ``benchmarks/<name>.py`` as a freshly executed module."""
    return _load(ROOT / "benchmarks" / f"{name}.py")
