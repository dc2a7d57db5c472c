"""An explanation stage cut inside ML-IRL resumes from its saved state (``irl_progress/``) to the
result of the uninterrupted stage, with the demonstrations saved with it even where the agent's
policy now acts a little differently (a device that is not bit-reproducible), and a saved state of
another configuration is not resumed."""

from __future__ import annotations

import dataclasses
import json
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_explain_batched import _setup

from utility_jax import aot
from utility_jax.checkpoint import latest_checkpoint, read_meta
from utility_jax.errors import DeviceMemoryError
from utility_jax.explain import run_explanation_batched, stage


def test_an_explanation_cut_inside_ml_irl_resumes_to_the_uninterrupted_result(tmp_path,
                                                                              monkeypatch):
    env, cfg, policy_fn, actors, keys = _setup()
    cfg = dataclasses.replace(cfg, irl_checkpoint_s=0.0, viewer=False, progress=False)
    n_it = cfg.irl.sac.num_chunks
    assert n_it == 3
    full_dirs = [tmp_path / "full" / f"seed{i}" for i in range(2)]
    full = run_explanation_batched(env, policy_fn, actors, cfg, full_dirs, keys)
    assert not (full_dirs[0] / stage.IRL_PROGRESS).exists()  # removed once saved
    assert full[0].metrics["irl_resumed_after"] == 0

    dirs = [tmp_path / "cut" / f"seed{i}" for i in range(2)]
    real, calls = stage._per_seed, []

    def cut_at_iteration_2(d, n):
        calls.append(1)  # the demonstrations' returns, then one call per ML-IRL iteration
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real(d, n)

    monkeypatch.setattr(stage, "_per_seed", cut_at_iteration_2)
    with pytest.raises(KeyboardInterrupt):
        run_explanation_batched(env, policy_fn, actors, cfg, dirs, keys)
    monkeypatch.setattr(stage, "_per_seed", real)
    ckpt_dir = dirs[0] / stage.IRL_PROGRESS
    ckpt = latest_checkpoint(ckpt_dir)
    assert ckpt is not None and read_meta(ckpt)["index"] == 1
    assert all(len((d / "irl_metrics.jsonl").read_text().splitlines()) == 1 for d in dirs)
    assert not (dirs[0] / "explanation.json").exists()

    # Not resumed: a state of another fingerprint, or whose metric lines are missing.
    fp = read_meta(ckpt)["fingerprint"]
    assert stage._resume_irl(ckpt_dir, "another", n_it, None, dirs, False) == (0, None, [])
    copy = [tmp_path / "copy" / f"seed{i}" for i in range(2)]
    for d, c in zip(dirs, copy, strict=True):
        shutil.copytree(d, c)
    (copy[1] / "irl_metrics.jsonl").write_text("")
    assert stage._resume_irl(copy[0] / stage.IRL_PROGRESS, fp, n_it, None, copy,
                             False) == (0, None, [])

    # Run again where the agents act a little differently (a GPU's scatter-adds, other XLA flags
    # on a CPU: session 68's dev CPU run restarted ML-IRL because its new demonstrations were
    # not bit-identical): ML-IRL resumes on the saved demonstrations.
    def nudged(a, o, k):
        return policy_fn(a, o, k) * (1.0 - 1e-6)

    obs = jnp.full((4, env.observation_size), 0.3)
    a0 = jax.tree_util.tree_map(lambda x: x[0], actors)
    k0 = jax.random.PRNGKey(1)
    assert not np.array_equal(np.asarray(nudged(a0, obs, k0)), np.asarray(policy_fn(a0, obs, k0)))
    resumed = run_explanation_batched(env, nudged, actors, cfg, dirs, keys)
    assert resumed[0].metrics["irl_resumed_after"] == 1
    assert not ckpt_dir.exists()
    for a, b in zip(full, resumed, strict=True):
        # pairs: the demonstrated states and actions of the top-K, so the saved demonstrations
        for name in ("reward_params", "reward_scale", "actor_params", "q_params", "pairs",
                     "cost_params", "level"):
            for x, y in zip(jax.tree_util.tree_leaves(getattr(a, name)),
                            jax.tree_util.tree_leaves(getattr(b, name)), strict=True):
                np.testing.assert_array_equal(np.asarray(x), np.asarray(y), err_msg=name)
    for f, d in zip(full_dirs, dirs, strict=True):
        got = [json.loads(x) for x in (d / "irl_metrics.jsonl").read_text().splitlines()]
        want = [json.loads(x) for x in (f / "irl_metrics.jsonl").read_text().splitlines()]
        assert got == want and len(got) == n_it


def test_a_stage_out_of_device_memory_after_ml_irl_goes_on_after_ml_irl(tmp_path, monkeypatch):
    """The misleading level's program finding too little free device memory raises
    ``DeviceMemoryError`` with its remedy; ML-IRL's state was saved after its last iteration (no
    timed save came before: irl_checkpoint_s is large), so the stage run again skips ML-IRL."""
    env, cfg, policy_fn, actors, keys = _setup()
    cfg = dataclasses.replace(cfg, irl_checkpoint_s=1e9, viewer=False, progress=False)
    n_it = cfg.irl.sac.num_chunks
    dirs = [tmp_path / f"seed{i}" for i in range(2)]
    real = aot.Program.check_memory

    def full_device(self):
        if self.name == "misleading":
            raise DeviceMemoryError(f"program {self.name!r} needs more. {self.hint}")
        real(self)

    monkeypatch.setattr(aot.Program, "check_memory", full_device)
    with pytest.raises(DeviceMemoryError, match="--misleading-pair-batch N .*now 32"):
        run_explanation_batched(env, policy_fn, actors, cfg, dirs, keys)
    ckpt = latest_checkpoint(dirs[0] / stage.IRL_PROGRESS)
    assert ckpt is not None and read_meta(ckpt)["index"] == n_it
    monkeypatch.setattr(aot.Program, "check_memory", real)
    again = run_explanation_batched(env, policy_fn, actors, cfg, dirs, keys)
    assert again[0].metrics["irl_resumed_after"] == n_it


def test_irl_checkpoint_s_is_validated():
    _, cfg, *_ = _setup()
    with pytest.raises(ValueError, match="irl_checkpoint_s must be >= 0 or None"):
        dataclasses.replace(cfg, irl_checkpoint_s=-1.0).validate()
