"""benchmarks/checkpoint_save.py: buffers filled to a fraction, their save times and sizes."""

from __future__ import annotations

import json

import numpy as np
import pytest
from experiment_scripts import load_benchmark


def _bench():
    return load_benchmark("checkpoint_save")


def test_filled_buffer_has_random_rows_then_zeros_and_saves_smaller_when_emptier(tmp_path):
    mod = _bench()
    buf = mod.filled_buffer(2, 100, 3, 2, 0.25, np.random.default_rng(0))
    obs = np.asarray(buf.data.obs)
    assert obs.shape == (2, 100, 3) and np.asarray(buf.data.reward).shape == (2, 100)
    assert np.all(obs[:, :25] != 0) and np.all(obs[:, 25:] == 0)
    assert np.asarray(buf.size).tolist() == [25, 25] and np.asarray(buf.pos).tolist() == [25, 25]
    out = tmp_path / "ckpt.json"
    res = mod.main(["--task", "point_mass", "--seeds", "2", "--capacity", "20000", "--fractions",
                    "0", "0.5", "1", "--repeats", "1", "--out", str(out)])
    assert json.loads(out.read_text())["rows"] == res["rows"]
    disk = [r["disk_mb"] for r in res["rows"]]
    # Orbax compresses: the zero rows of an emptier buffer take (almost) no room on disk.
    assert disk[0] < 0.1 * disk[2] and disk[0] < disk[1] < disk[2]
    assert res["rows"][2]["ratio_to_full"] == 1.0
    with pytest.raises(SystemExit, match="must include 1.0"):
        mod.main(["--task", "point_mass", "--fractions", "0", "0.5", "--out", str(out)])
