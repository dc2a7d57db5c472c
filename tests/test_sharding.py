"""Seed sweeps sharded over 4 (and 2) forced CPU host devices equal the unsharded sweep per seed.

XLA_FLAGS must be set before jax is imported, so the checks run in subprocesses (shared by the
tests through module fixtures) that print a JSON summary; each test asserts one part of it.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import pytest

from utility_jax.sharding import seed_mesh

# Full suite only (`make test-all`): the forced-device subprocesses compile each sweep three
# times (about 220 s of CI).
pytestmark = pytest.mark.slow

CHECKS = textwrap.dedent(r"""
    import json, shutil, sys
    from pathlib import Path

    import jax
    import numpy as np

    from utility_jax.agents.runner import run_sac, seed_keys
    from utility_jax.agents.sac import SACHParams
    from utility_jax.agents.train import SAC, sweep_hparams
    from utility_jax.envs import make_env
    from utility_jax.presets import AGENT_PRESETS
    from utility_jax.sharding import devices_of, seed_mesh, shard_seeds, sweep_jit

    out = {"local_devices": jax.local_device_count()}

    def compare(ref, got):
        # Floats: tight allclose (XLA may reassociate per-device reductions of S/N seeds);
        # integers and keys (counters, buffer positions, PRNG keys): exact.
        ra, ga = jax.tree_util.tree_leaves(ref), jax.tree_util.tree_leaves(got)
        assert len(ra) == len(ga)
        close, exact, worst = True, True, 0.0
        for a, b in zip(ra, ga):
            a, b = np.asarray(a), np.asarray(b)
            if a.shape != b.shape:
                return {"close": False, "ints_exact": False, "max_abs_diff": None}
            if np.issubdtype(a.dtype, np.floating):
                close &= bool(np.allclose(b, a, rtol=1e-5, atol=1e-6))
                if a.size:
                    worst = max(worst, float(np.max(np.abs(a.astype(np.float64) - b))))
            else:
                exact &= bool(np.array_equal(a, b))
        return {"close": close, "ints_exact": exact, "max_abs_diff": worst}

    def placement(tree, seeds):
        leaves = jax.tree_util.tree_leaves(tree)
        return {"devices": devices_of(tree),
                "specs": sorted({tuple(x.sharding.spec) for x in leaves}),
                "seeds_per_shard": sorted({s.data.shape[0] for x in leaves
                                           for s in x.addressable_shards})}

    env = make_env("point_mass", delay=5, episode_length=10)
    sac = SAC(AGENT_PRESETS["tiny"], env)
    keys, hps = seed_keys(0, 4), sweep_hparams(SACHParams(), 4)
    ref = jax.jit(jax.vmap(sac.train))(keys, hps)
    out["ref_devices"] = devices_of(ref)
    for n in (4, 2):
        got = sweep_jit(sac.train, seed_mesh(n, seeds=4))(keys, hps)
        out[f"train_{n}"] = {**compare(ref, got), **placement(got, 4)}
        # The per-seed eval curve, seed by seed.
        out[f"train_{n}"]["eval_return"] = np.asarray(got[1]["eval_return"]).T.tolist()
    out["ref_eval_return"] = np.asarray(ref[1]["eval_return"]).T.tolist()

    # The host loop with a mesh: same per-seed results as without, and an interrupted sharded run
    # resumes bit-identically to an uninterrupted sharded one.
    mesh = seed_mesh(4)
    tmp = Path(sys.argv[1])
    plain, plain_recs, _ = run_sac(sac, tmp / "plain", seeds=4, progress=False)
    full, full_recs, _ = run_sac(sac, tmp / "full", seeds=4, progress=False, mesh=mesh)
    run_sac(sac, tmp / "cut", seeds=4, progress=False, mesh=mesh, stop_after_chunks=1)
    shutil.copytree(tmp / "cut", tmp / "cut_at_1")  # resumed on other device counts (CROSS)
    resumed, res_recs, _ = run_sac(SAC(sac.cfg, env), tmp / "cut", seeds=4, progress=False,
                                   mesh=mesh)
    out["runner"] = {**compare(plain, full), **placement(full, 4),
                     "records_seeds": sorted({r["seed"] for r in full_recs}),
                     "eval_close": bool(np.allclose([r["eval_return"] for r in full_recs],
                                                    [r["eval_return"] for r in plain_recs],
                                                    rtol=1e-5, atol=1e-5))}
    bit = compare(full, resumed)
    out["resume"] = {"bit_identical": bit["ints_exact"] and bit["max_abs_diff"] == 0.0,
                     "chunks": sorted({r["chunk"] for r in res_recs}), **placement(resumed, 4)}

    # No collectives: the seeds never talk to each other.
    hlo = sweep_jit(sac.chunk, mesh).jitted.lower(full, shard_seeds(sweep_hparams(SACHParams(), 4), mesh),
                                                  None).compile().as_text()
    out["collectives"] = [c for c in ("all-gather", "all-reduce", "reduce-scatter",
                                      "collective-permute", "all-to-all") if c in hlo]

    def error(fn):
        try:
            fn()
        except ValueError as e:
            return str(e)
        return None

    out["errors"] = {
        "too_many_devices": error(lambda: seed_mesh(8)),
        "zero_devices": error(lambda: seed_mesh(0)),
        "seeds_not_divisible": error(lambda: seed_mesh(4, seeds=6)),
        "leaf_not_divisible": error(lambda: shard_seeds(np.zeros((3, 2)), mesh)),
        "runner_not_divisible": error(lambda: run_sac(sac, tmp / "bad", seeds=6, progress=False,
                                                      mesh=mesh)),
    }
    out["auto"] = {"none": seed_mesh().size, "seeds_6": seed_mesh(seeds=6).size,
                   "seeds_2": seed_mesh(seeds=2).size, "seeds_8": seed_mesh(seeds=8).size}
    print("RESULT " + json.dumps(out))
""")

# A checkpoint written on 4 devices after 1 of 2 chunks, resumed in a process with 2 devices: on a
# 2-device mesh and without a mesh. Both must end where the uninterrupted 4-device run ended.
CROSS = textwrap.dedent(r"""
    import json, shutil, sys
    from pathlib import Path

    import jax
    import numpy as np

    from utility_jax.agents.runner import run_sac
    from utility_jax.agents.train import SAC
    from utility_jax.checkpoint import latest_checkpoint, restore_checkpoint
    from utility_jax.envs import make_env
    from utility_jax.presets import AGENT_PRESETS
    from utility_jax.sharding import devices_of, placed_like, seed_mesh

    tmp = Path(sys.argv[1])
    sac = SAC(AGENT_PRESETS["tiny"], make_env("point_mass", delay=5, episode_length=10))
    out = {"local_devices": jax.local_device_count()}
    full = None
    for name, mesh in (("mesh_2", seed_mesh(2)), ("no_mesh", None)):
        shutil.copytree(tmp / "cut_at_1", tmp / name)
        ts, recs, _ = run_sac(sac, tmp / name, seeds=4, progress=False, mesh=mesh)
        if full is None:
            full = restore_checkpoint(latest_checkpoint(tmp / "full" / "checkpoints"),
                                      placed_like(ts, None))
        fa, ta = jax.tree_util.tree_leaves(full), jax.tree_util.tree_leaves(ts)
        floats = [(np.asarray(a), np.asarray(b)) for a, b in zip(fa, ta)
                  if np.issubdtype(np.asarray(a).dtype, np.floating)]
        out[name] = {
            "devices": devices_of(ts), "chunks": sorted({r["chunk"] for r in recs}),
            "ints_exact": all(np.array_equal(np.asarray(a), np.asarray(b)) for a, b in zip(fa, ta)
                              if not np.issubdtype(np.asarray(a).dtype, np.floating)),
            "close": all(np.allclose(b, a, rtol=1e-5, atol=1e-6) for a, b in floats)}
    print("RESULT " + json.dumps(out))
""")


def _run(code: str, devices: int, tmp) -> dict:
    env = {**os.environ, "XLA_FLAGS": f"--xla_force_host_platform_device_count={devices}",
           "JAX_PLATFORMS": "cpu"}
    p = subprocess.run([sys.executable, "-c", code, str(tmp)], env=env, capture_output=True,
                       text=True, timeout=900)
    lines = [ln for ln in p.stdout.splitlines() if ln.startswith("RESULT ")]
    assert p.returncode == 0 and lines, f"subprocess failed ({p.returncode}):\n{p.stderr[-4000:]}"
    return json.loads(lines[-1][len("RESULT "):])


@pytest.fixture(scope="module")
def run_dirs(tmp_path_factory):
    return tmp_path_factory.mktemp("sharding")


@pytest.fixture(scope="module")
def result(run_dirs) -> dict:
    return _run(CHECKS, 4, run_dirs)


@pytest.fixture(scope="module")
def cross(result, run_dirs) -> dict:
    # Needs the run directories `result` wrote.
    return _run(CROSS, 2, run_dirs)


def test_four_devices_are_forced(result):
    assert result["local_devices"] == 4
    assert result["ref_devices"] == 1


@pytest.mark.parametrize("n", [4, 2])
def test_sharded_train_equals_unsharded_per_seed(result, n):
    r = result[f"train_{n}"]
    assert r["ints_exact"], "keys / counters / buffer positions differ"
    # Relative, not absolute: one float32 ulp of a value in [8, 16) is already 1.9e-6, and
    # per-device reductions may round differently (seen on another CPU model); a mix-up of
    # seeds changes the state at 1e-1 or more.
    assert r["close"], f"float state differs beyond rtol 1e-5: max |diff| {r['max_abs_diff']}"
    for got, ref in zip(r["eval_return"], result["ref_eval_return"], strict=True):
        assert got == pytest.approx(ref, rel=1e-5, abs=1e-5)


@pytest.mark.parametrize("n", [4, 2])
def test_sharded_outputs_are_split_over_the_devices(result, n):
    r = result[f"train_{n}"]
    assert r["devices"] == n
    assert r["specs"] == [["seeds"]]
    assert r["seeds_per_shard"] == [4 // n]


def test_runner_with_mesh_equals_runner_without(result):
    r = result["runner"]
    assert r["devices"] == 4 and r["seeds_per_shard"] == [1]
    assert r["ints_exact"] and r["close"] and r["eval_close"]
    assert r["records_seeds"] == [0, 1, 2, 3]


def test_sharded_resume_is_bit_identical(result):
    r = result["resume"]
    assert r["bit_identical"]
    assert r["chunks"] == [1]
    assert r["devices"] == 4 and r["seeds_per_shard"] == [1]


def test_sharded_chunk_has_no_collectives(result):
    assert result["collectives"] == []


def test_bad_device_and_seed_counts_raise_with_advice(result):
    e = result["errors"]
    assert e["too_many_devices"] and "--devices <= 4" in e["too_many_devices"]
    assert "xla_force_host_platform_device_count=8" in e["too_many_devices"]
    assert e["zero_devices"] and ">= 1" in e["zero_devices"]
    assert e["seeds_not_divisible"] and "--seeds 8 or 4" in e["seeds_not_divisible"]
    assert "--devices 3" in e["seeds_not_divisible"]
    assert e["leaf_not_divisible"] and "cannot be split evenly over 4 devices" in e["leaf_not_divisible"]
    assert e["runner_not_divisible"] and "--seeds 8" in e["runner_not_divisible"]


def test_automatic_device_count_divides_the_seeds(result):
    assert result["auto"] == {"none": 4, "seeds_6": 3, "seeds_2": 2, "seeds_8": 4}


def test_one_device_in_process():
    # This process sees one CPU device (no forced count): asking for two says what to do.
    import jax

    if jax.local_device_count() != 1:
        pytest.skip("needs a single-device process")
    assert seed_mesh().size == 1 and seed_mesh(seeds=5).size == 1
    with pytest.raises(ValueError, match="more devices than the 1 local"):
        seed_mesh(2)


@pytest.mark.parametrize("name, devices", [("mesh_2", 2), ("no_mesh", 1)])
def test_checkpoint_of_4_devices_resumes_on_other_device_counts(cross, name, devices):
    assert cross["local_devices"] == 2
    r = cross[name]
    assert r["devices"] == devices and r["chunks"] == [1]
    assert r["ints_exact"] and r["close"]


RUN_CLI = textwrap.dedent(r"""
    import json, sys
    from pathlib import Path

    from utility_jax import run

    out = Path(sys.argv[1])
    base = ["--task", "point_mass", "--delay", "5", "--episode-length", "10", "--preset", "tiny",
            "--no-progress", "--agent-only", "--seeds", "4", "--out", str(out)]
    res = {}
    for devices in (1, 4):
        d = run.main(base + ["--name", f"dev{devices}", "--devices", str(devices)])
        ev = json.loads((d / "agent" / "evaluation.json").read_text())
        res[str(devices)] = ev["per_seed_eval_return"]
    try:
        run.main(base + ["--name", "bad", "--devices", "3"])
        res["bad"] = None
    except SystemExit as e:
        res["bad"] = str(e)
    print("RESULT " + json.dumps(res))
""")


def test_run_devices_flag_shards_the_cli_sweep_with_the_same_results(tmp_path):
    res = _run(RUN_CLI, 4, tmp_path)
    assert res["1"] == pytest.approx(res["4"], rel=1e-4, abs=1e-4)
    assert res["bad"] is not None and "--seeds" in res["bad"]
