"""The device scripts (experiments/device/*.sh) parse: a syntax error there would only show on
the GPU machine, after the call's start-up time is spent."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

SCRIPTS = sorted((Path(__file__).resolve().parents[1] / "experiments" / "device").glob("*.sh"))


def test_there_are_device_scripts():
    assert len(SCRIPTS) >= 10 and any(s.name == "from_bundle.sh" for s in SCRIPTS)


@pytest.mark.parametrize("script", SCRIPTS, ids=lambda s: s.name)
def test_device_script_parses(script):
    got = subprocess.run(["bash", "-n", str(script)], capture_output=True, text=True)
    assert got.returncode == 0, got.stderr
