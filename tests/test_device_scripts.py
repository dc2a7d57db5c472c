"""The device scripts (experiments/device/*.sh) parse: a syntax error there would only show on
the GPU machine, after the call's start-up time is spent."""

from __future__ import annotations

import os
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


@pytest.mark.parametrize("env", [{}, {"BUNDLE": "b.tgz"}, {"PROBE": "--theta-lr 1e-4"}])
def test_bundle_pair_stops_with_its_usage_before_setup(env):
    """Without both BUNDLE and PROBE it says how to call it, before installing anything."""
    base = {k: v for k, v in os.environ.items() if k not in ("BUNDLE", "PROBE")}
    script = SCRIPTS[0].parent / "bundle_pair.sh"
    got = subprocess.run(["bash", str(script), "100"], capture_output=True, text=True,
                         env={**base, **env}, cwd=script.parents[2])
    assert got.returncode == 2 and "usage: BUNDLE=" in got.stderr
    assert "setup.sh" not in got.stderr


def test_stamp_prefixes_each_line_with_the_clock_and_keeps_the_exit_status():
    """setup.sh's ``stamp`` (paper_cell.sh pipes its run through it): every line gets HH:MM:SS,
    nothing is lost, and ${PIPESTATUS[0]} is still the command's."""
    setup = SCRIPTS[0].parent / "setup.sh"
    body = setup.read_text()
    func = body[body.index("stamp() {"):body.index("\n}\n", body.index("stamp() {")) + 3]
    got = subprocess.run(["bash", "-c", func + '(echo one; echo "two 2"; exit 3) | stamp; '
                          'echo "exit ${PIPESTATUS[0]}"'], capture_output=True, text=True)
    lines = got.stdout.splitlines()
    assert [ln[9:] for ln in lines[:2]] == ["one", "two 2"] and lines[2] == "exit 3"
    assert all(len(ln.split()[0]) == 8 and ln[2] == ln[5] == ":" for ln in lines[:2])
