"""Import a script of ``experiments/`` as a module (imported as ``from experiment_scripts import
load_experiment``; experiments/ is not a package)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

EXPERIMENTS = Path(__file__).resolve().parents[1] / "experiments"


def load_experiment(name: str):
    """The script ``experiments/<name>.py`` as a freshly executed module."""
    spec = importlib.util.spec_from_file_location(name, EXPERIMENTS / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod
