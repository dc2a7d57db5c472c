"""Bundles of an explained run (utility_jax.portable) and runs started from one."""

from __future__ import annotations

import io
import json
import os
import shutil
import subprocess
import sys
import tarfile
from pathlib import Path

import jax
import numpy as np
import orbax.checkpoint as ocp
import pytest

from utility_jax import portable, run
from utility_jax.checkpoint import latest_checkpoint
from utility_jax.envs import make_env
from utility_jax.errors import RunDirError
from utility_jax.explain import explain_preset, load_explanation
from utility_jax.pipeline import method_dir, method_label

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
import paper_tables  # noqa: E402

PIPE = ["--task", "point_mass", "--delay", "5", "--episode-length", "10", "--preset", "tiny",
        "--no-progress"]


def _final_state(run_dir: Path, method: str) -> tuple[str, dict]:
    ckpt = latest_checkpoint(run_dir / method_dir(method) / "checkpoints")
    raw = ocp.Checkpointer(ocp.StandardCheckpointHandler()).restore((ckpt / "state").absolute())
    return ckpt.name, {k: np.asarray(v) for k, v in raw.items()}


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    """A tiny explained run (2 seeds, constraint only), with a paper_run_id, and its bundle."""
    root = tmp_path_factory.mktemp("portable")
    src = run.main(PIPE + ["--seeds", "2", "--out", str(root), "--name", "src",
                           "--methods", "constraint-only"])
    (src / "paper_run_id").write_text("src-0123abcd")
    records = root / "records"
    records.mkdir()
    (records / "delayed_point_mass.json").write_text(json.dumps({"runs": [
        {"run": "src-0123abcd", "methods": {"sac": {}}},
        {"run": "other", "methods": {"sac": {}}}]}))
    bundle = portable.export_bundle(src, root / "src.tgz", records)
    return root, src, bundle


def test_a_run_from_the_bundle_equals_the_same_method_in_the_source_run(source):
    root, src, bundle = source
    meta = portable.read_bundle(bundle)
    assert meta["paper_run_id"] == "src-0123abcd" and meta["config"]["seeds"] == 2
    assert [r["run"] for r in meta["records"]] == ["src-0123abcd"]  # only the run's own
    with tarfile.open(bundle) as tar:  # no agent state, no Q_omega, no checkpoints
        names = tar.getnames()
    assert not any("checkpoints" in n or "explanation_state" in n for n in names)
    assert {"agent/metrics.jsonl", "agent/evaluation.json",
            "explain/seed1/carried.npz"} <= set(names)

    new = run.main(["--from-bundle", str(bundle), "--out", str(root), "--name", "fb",
                    "--methods", "constraint-only", "--no-progress"])
    assert not (new / "agent" / "checkpoints").exists()  # no agent was trained
    cfg = json.loads((new / "config.json").read_text())
    assert cfg["task"] == "point_mass" and cfg["seeds"] == 2 and cfg["preset"] == "tiny"
    assert cfg["from_bundle"]["paper_run_id"] == "src-0123abcd"
    # Each seed's explanation is the source's on every array the bundle carries; Q_omega is NaN.
    env = make_env("point_mass", delay=5, episode_length=10)
    for seed in (0, 1):
        a = load_explanation(src / "explain" / f"seed{seed}", env, explain_preset("tiny"))
        b = load_explanation(new / "explain" / f"seed{seed}", env, explain_preset("tiny"))
        for x, y in zip(jax.tree_util.tree_leaves(portable._carried(a)),
                        jax.tree_util.tree_leaves(portable._carried(b)), strict=True):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
        assert all(np.isnan(np.asarray(q)).all() for q in jax.tree_util.tree_leaves(b.q_params))
        assert a.metrics == b.metrics
    # The method's stage ends in the same state, bit for bit, and reports the same returns.
    name_a, st_a = _final_state(src, "constraint-only")
    name_b, st_b = _final_state(new, "constraint-only")
    assert name_a == name_b and st_a.keys() == st_b.keys()
    assert all(np.array_equal(st_a[k], st_b[k]) for k in st_a)
    rep_a = json.loads((src / "report.json").read_text())
    rep_b = json.loads((new / "report.json").read_text())
    for label in ("SAC agent", "constraint only"):
        assert rep_a["final_returns_per_seed"][label] == rep_b["final_returns_per_seed"][label]
    assert rep_a["method_budgets"] == rep_b["method_budgets"]
    assert rep_b["from_bundle"]["source"] == "src"
    assert "from the bundle" in (new / "report.md").read_text()
    # Resumed (as paper_tables' lanes are), it trains no agent either and keeps its results.
    run.main(["--resume", str(new), "--methods", "constraint-only", "--no-progress"])
    assert not (new / "agent" / "checkpoints").exists()
    rep_c = json.loads((new / "report.json").read_text())
    assert rep_c["final_returns_per_seed"] == rep_b["final_returns_per_seed"]


def test_probes_read_a_seeds_explanation_from_a_bundle_as_from_its_run(source):
    """experiments/run_dir_tools.py (hypergradient_snr.py and the other probes) takes a bundle
    where it takes a run directory: the same explanation, without Q_omega."""
    import run_dir_tools

    _, src, bundle = source
    saved_b, _, seed_b, ex_b = run_dir_tools.load_seed_explanation(bundle, 1)
    saved_s, _, seed_s, ex_s = run_dir_tools.load_seed_explanation(src, 1)
    assert seed_b == seed_s == 1 and saved_b["preset"] == saved_s["preset"] == "tiny"
    got, want = (jax.tree_util.tree_leaves(portable._carried(e)) for e in (ex_b, ex_s))
    assert len(got) == len(want) > 0
    for g, w in zip(got, want, strict=True):
        np.testing.assert_array_equal(np.asarray(g), np.asarray(w))
    assert all(np.isnan(np.asarray(x)).all() for x in jax.tree_util.tree_leaves(ex_b.q_params))


def test_a_run_from_a_bundle_refuses_what_needs_the_agent_or_another_run(source, tmp_path):
    root, _, bundle = source
    base = ["--from-bundle", str(bundle), "--out", str(tmp_path), "--no-progress"]
    with pytest.raises(SystemExit, match=r"sac, rice cannot run"):
        run.main(base + ["--methods", "utility", "sac", "rice"])
    with pytest.raises(SystemExit, match="rice-constraint cannot run"):
        run.main(base + ["--methods", "rice-constraint"])
    with pytest.raises(SystemExit, match="--agent-only cannot run"):
        run.main(base + ["--agent-only"])
    with pytest.raises(SystemExit, match=r"task='point_mass', not 'hopper'"):
        run.main(base + ["--task", "hopper", "--methods", "utility"])
    with pytest.raises(SystemExit, match="seeds=2, not 3"):
        run.main(base + ["--seeds", "3", "--methods", "utility"])
    # Another ML-IRL option needs the agent's actors: a bundle from before session 55 has none.
    old = _without_actors(bundle, tmp_path / "old.tgz")
    with pytest.raises(SystemExit, match=r"irl_objective=None \(the default\), not 'episode' "
                                         "and its bundle has no agent actors"):
        run.main(["--from-bundle", str(old), "--out", str(tmp_path), "--no-progress",
                  "--irl-objective", "episode", "--methods", "utility"])
    with pytest.raises(SystemExit, match=r"irl_reward_lr=None \(the default\), not 0.0001 "
                                         "and its bundle has no agent actors"):
        run.main(["--from-bundle", str(old), "--out", str(tmp_path), "--no-progress",
                  "--irl-reward-lr", "1e-4", "--methods", "utility"])
    with pytest.raises(SystemExit, match="--total-env-steps changes the agent"):
        run.main(base + ["--total-env-steps", "999", "--methods", "utility"])
    with pytest.raises(SystemExit, match="give one of them"):
        run.main(base + ["--resume", str(root / "src")])
    with pytest.raises(SystemExit, match="no bundle at"):
        run.main(["--from-bundle", str(tmp_path / "none.tgz"), "--out", str(tmp_path)])
    cut = tmp_path / "cut.tgz"  # a transfer cut short
    cut.write_bytes(bundle.read_bytes()[: bundle.stat().st_size // 2])
    with pytest.raises(SystemExit, match="not a readable bundle|could not be unpacked"):
        run.main(["--from-bundle", str(cut), "--out", str(tmp_path), "--methods", "utility"])
    other = tmp_path / "other.tgz"
    with tarfile.open(other, "w:gz") as tar:
        data = json.dumps({"format": portable.FORMAT, "version": 99}).encode()
        info = tarfile.TarInfo("bundle.json")
        info.size = len(data)
        tar.addfile(info, io.BytesIO(data))
    with pytest.raises(SystemExit, match="layout 99"):
        run.main(["--from-bundle", str(other), "--out", str(tmp_path)])
    assert not any(tmp_path.glob("*/config.json"))  # no run was started by any of them


def _without_actors(bundle: Path, dest: Path) -> Path:
    """A copy of ``bundle`` as exported before session 55: no agent actors."""
    with tarfile.open(bundle) as src, tarfile.open(dest, "w:gz") as out:
        for m in src.getmembers():
            if m.name == portable.ACTORS:
                continue
            data = src.extractfile(m).read() if m.isfile() else None
            if m.name == "bundle.json":
                meta = json.loads(data)
                del meta["agent_actors"]
                data = json.dumps(meta).encode()
                m.size = len(data)
            out.addfile(m, io.BytesIO(data) if data is not None else None)
    return dest


def test_a_run_from_the_bundle_with_other_irl_options_explains_the_agent_again(source):
    """With the actors it carries, a run from the bundle given another ML-IRL budget explains
    the agent again, and equals a run that trained the same agent with that budget."""
    root, src, bundle = source
    assert portable.read_bundle(bundle)["agent_actors"]
    with tarfile.open(bundle) as tar:
        assert portable.ACTORS in tar.getnames()
    tail = ["--irl-iterations", "2", "--methods", "constraint-only", "--no-progress"]
    new = run.main(["--from-bundle", str(bundle), "--out", str(root), "--name", "fb_it2", *tail])
    assert not (new / "agent" / "checkpoints").exists()  # the agent was not trained again
    cfg = json.loads((new / "config.json").read_text())
    assert cfg["irl_iterations"] == 2 and cfg["from_bundle"]["explained_again"]
    direct = run.main(PIPE + ["--seeds", "2", "--out", str(root), "--name", "direct_it2", *tail])
    env = make_env("point_mass", delay=5, episode_length=10)
    for seed in (0, 1):
        a, b, c = (load_explanation(d / "explain" / f"seed{seed}", env, explain_preset("tiny"))
                   for d in (src, new, direct))
        assert b.metrics["irl_iterations"] == c.metrics["irl_iterations"] == 2
        assert a.metrics["irl_iterations"] == 3  # the bundle's own: the tiny preset's
        for y, z in zip(jax.tree_util.tree_leaves(portable._carried(b)),
                        jax.tree_util.tree_leaves(portable._carried(c)), strict=True):
            np.testing.assert_array_equal(np.asarray(y), np.asarray(z))
    assert _final_state(new, "constraint-only")[1].keys() == _final_state(
        direct, "constraint-only")[1].keys()
    for k, v in _final_state(new, "constraint-only")[1].items():
        np.testing.assert_array_equal(v, _final_state(direct, "constraint-only")[1][k])
    # Its bundle carries the actors it was given, so a probe of it can explain again too.
    again = portable.export_bundle(new, root / "fb_it2.tgz")
    assert portable.read_bundle(again)["agent_actors"]
    # ... or demonstrate the agent without a run directory (experiments/imitation_probe.py).
    task_env, agent, actors, cfg = portable.bundle_actors(bundle)
    assert task_env.episode_length == env.episode_length
    assert cfg["seeds"] == 2 and type(agent).__name__ == "SAC"
    for y, z in zip(jax.tree_util.tree_leaves(actors), jax.tree_util.tree_leaves(
            portable.final_actors(src, json.loads((src / "config.json").read_text()), env)),
            strict=True):
        np.testing.assert_array_equal(np.asarray(y), np.asarray(z))
    with pytest.raises(portable.BundleError, match="carries no agent actors"):
        portable.bundle_actors(_without_actors(bundle, root / "old_probe.tgz"))


def test_export_refuses_a_run_without_its_explanation_or_agent(source, tmp_path):
    _, src, _ = source
    with pytest.raises(RunDirError, match="not a run directory"):
        portable.export_bundle(tmp_path, tmp_path / "b.tgz")
    part = tmp_path / "part"
    shutil.copytree(src, part, symlinks=True)
    shutil.rmtree(part / "explain" / "seed1" / "explanation_state")
    with pytest.raises(RunDirError, match="seed 1 .* has no saved explanation"):
        portable.export_bundle(part, tmp_path / "b.tgz")
    assert not (tmp_path / "b.tgz").exists() and not (tmp_path / "b.tgz.tmp").exists()
    (part / "agent" / "evaluation.json").unlink()
    with pytest.raises(RunDirError, match="agent stage has not finished"):
        portable.export_bundle(part, tmp_path / "b.tgz")
    with pytest.raises(SystemExit, match="no bundle at"):
        portable.main(["show", str(tmp_path / "b.tgz")])


def _bundle_with_records(path: Path, records: list[dict], delay: int = 20, **config) -> Path:
    """A bundle holding only its bundle.json (what read_bundle and the records need)."""
    meta = {"format": portable.FORMAT, "version": portable.VERSION, "source": "cell",
            "paper_run_id": "cell-1", "created": "now", "explanation_metrics": {},
            "records": records, "config": {"task": "hopper", "delay": delay,
                                           "episode_length": 100, "seeds": 2, "preset": "gpu",
                                           **config}}
    with tarfile.open(path, "w:gz") as tar:
        data = json.dumps(meta).encode()
        info = tarfile.TarInfo("bundle.json")
        info.size = len(data)
        tar.addfile(info, io.BytesIO(data))
    return path


def _record(run_id: str, method: str, finals: list[float], **kw) -> dict:
    return {"run": run_id, "commit": "c", "device": "d", "command": "x", "seeds": 2,
            "agent": [10.0, 20.0], "stage_wall_s": {}, "concurrent": 1,
            "methods": {method: {"label": method_label(method),
                                 "final_per_seed": finals, "wall_s": 1.0}}, **kw}


def test_runs_from_a_bundle_are_paired_with_the_bundles_sac_continued(tmp_path):
    bundle = _bundle_with_records(tmp_path / "b.tgz", [
        _record("cell-1", "sac", [11.0, 22.0]), _record("cell-1", "utility", [5.0, 6.0])])
    out = tmp_path / "probe"
    assert paper_tables.merge_bundle_records(bundle, out) == 2
    assert paper_tables.merge_bundle_records(bundle, out) == 0  # once only
    path = out / "delayed_hopper.json"
    # The bundle's own run's methods do not count as done for runs from the bundle.
    assert paper_tables.done_methods(path) == {"sac", "utility"}
    assert paper_tables.done_methods(path, "cell-1") == set()
    data = json.loads(path.read_text())
    data["runs"].append(_record("probe-9", "utility", [15.0, 26.0], agent_run="cell-1"))
    path.write_text(json.dumps(data))
    assert paper_tables.done_methods(path, "cell-1") == {"utility"}
    cell = paper_tables.collect(out)["delayed"]["hopper"]["UTILITY"]
    assert cell["final"] == [15.0, 26.0]  # the run from the bundle, the latest
    assert cell["continued"] == [11.0, 22.0]  # paired with the bundle's SAC continued
    assert paper_tables.bundle_option(["--theta-lr", "1", "--from-bundle", "b.tgz"]) == Path(
        "b.tgz")
    assert paper_tables.bundle_option(["--from-bundle=c.tgz"]) == Path("c.tgz")
    assert paper_tables.bundle_option(["--theta-lr", "1"]) is None


def _from_bundle_sh(bundle: Path | None, *args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}:{os.environ['PATH']}"}
    env.pop("BUNDLE", None)
    if bundle is not None:
        env["BUNDLE"] = str(bundle)
    return subprocess.run(["bash", "experiments/device/from_bundle.sh", *args], env=env,
                          cwd=Path(__file__).resolve().parents[1], capture_output=True,
                          text=True, timeout=120)


def test_from_bundle_sh_reads_the_cell_of_its_bundle_or_stops_before_running(tmp_path):
    good = _bundle_with_records(tmp_path / "good.tgz", [])
    assert paper_tables.bundle_cell(good) == ("hopper", "delayed", 2, "sac")
    ppo = _bundle_with_records(tmp_path / "ppo.tgz", [], agent_algo="ppo")  # Table 4's cell
    assert paper_tables.bundle_cell(ppo) == ("hopper", "delayed", 2, "ppo")
    other = _bundle_with_records(tmp_path / "other.tgz", [], delay=5)
    with pytest.raises(portable.BundleError, match="none of the paper settings"):
        paper_tables.bundle_cell(other)
    got = _from_bundle_sh(None, "100", "probe", "utility")
    assert got.returncode == 2 and "usage: BUNDLE=" in got.stderr
    got = _from_bundle_sh(good, "100")  # no method
    assert got.returncode == 2 and "usage: BUNDLE=" in got.stderr
    cut = tmp_path / "cut.tgz"
    cut.write_bytes(good.read_bytes()[:20])
    for bad, why in ((other, "none of the paper settings"), (cut, "not a readable bundle"),
                     (tmp_path / "none.tgz", "no bundle at")):
        got = _from_bundle_sh(bad, "100", "probe", "utility")
        assert got.returncode == 1, got.stderr
        assert "from_bundle.sh: " in got.stderr and why in got.stderr
        assert "exit:" not in got.stdout  # paper_cell.sh was not reached


def test_imitation_probe_demonstrates_a_seed_of_a_bundles_actors(source, tmp_path):
    """experiments/imitation_probe.py --bundle: ML-IRL alone on the demonstrations of one seed
    of the actors a bundle carries; a seed the bundle lacks, --agent-seed without --bundle and
    a bundle without actors are refused with the reason."""
    from experiment_scripts import load_experiment

    root, src, bundle = source
    probe = load_experiment("imitation_probe")
    args = ["--preset", "tiny", "--num-demos", "2", "--out", str(tmp_path / "p.json")]
    res = probe.main(["--bundle", str(bundle), "--agent-seed", "1", *args,
                      "--variants", "base", "lr3e-4_it120"])
    assert res["agent_seed"] == 1 and res["agent_run"] == str(bundle)
    base, lr = res["variants"]["base"], res["variants"]["lr3e-4_it120"]
    assert base["reward_lr"] == pytest.approx(1e-3) and lr["reward_lr"] == pytest.approx(3e-4)
    assert lr["iterations"] == 120 and len(lr["curve"]["irl_objective"]) == 120
    with pytest.raises(SystemExit, match=r"--agent-seed 2 is not one of the bundle's seeds 0\.\.1"):
        probe.main(["--bundle", str(bundle), "--agent-seed", "2", *args])
    with pytest.raises(SystemExit, match="--agent-seed goes with --bundle"):
        probe.main(["--agent-run", str(src), "--agent-seed", "1", *args])
    with pytest.raises(SystemExit, match="carries no agent actors"):
        probe.main(["--bundle", str(_without_actors(bundle, tmp_path / "old.tgz")), *args])


def test_an_agent_only_bundle_continues_a_cell_cut_before_its_explanation(source, tmp_path):
    """A run cut after its agent stage (no explanation yet) exports an agent-only bundle; a run
    from it explains the agent and equals the uncut run: the same explanations and the same
    method, bit for bit. Probes that need explanations refuse it, and without the agent's
    actors there is nothing to export."""
    import run_dir_tools

    root, src, _ = source
    cut = tmp_path / "cut"
    shutil.copytree(src, cut, symlinks=True)
    shutil.rmtree(cut / "explain")
    shutil.rmtree(cut / method_dir("constraint-only"))
    with pytest.raises(RunDirError, match="seed 0 .* has no saved explanation"):
        portable.export_bundle(cut, tmp_path / "full.tgz")
    bundle = portable.export_bundle(cut, tmp_path / "agent.tgz", agent_only=True)
    meta = portable.read_bundle(bundle)
    assert not portable.explained(meta) and meta["agent_actors"]
    assert portable.explained(portable.read_bundle(source[2]))
    with tarfile.open(bundle) as tar:
        assert not [n for n in tar.getnames() if n.startswith("explain/")]
    with pytest.raises(portable.BundleError, match="agent-only bundle"):
        run_dir_tools.load_seed_explanation(bundle, 1)
    new = run.main(["--from-bundle", str(bundle), "--out", str(root), "--name", "fb_agent",
                    "--methods", "constraint-only", "--no-progress"])
    assert json.loads((new / "config.json").read_text())["from_bundle"]["explained_again"]
    assert not (new / "agent" / "checkpoints").exists()
    env = make_env("point_mass", delay=5, episode_length=10)
    for seed in (0, 1):
        a, b = (load_explanation(d / "explain" / f"seed{seed}", env, explain_preset("tiny"))
                for d in (src, new))
        for y, z in zip(jax.tree_util.tree_leaves(portable._carried(a)),
                        jax.tree_util.tree_leaves(portable._carried(b)), strict=True):
            np.testing.assert_array_equal(np.asarray(y), np.asarray(z))
    want = _final_state(src, "constraint-only")
    got = _final_state(new, "constraint-only")
    assert got[0] == want[0] and got[1].keys() == want[1].keys()
    for k, v in got[1].items():
        np.testing.assert_array_equal(v, want[1][k])
    # The explained run from it exports a whole bundle again (it keeps the actors it was given).
    assert portable.explained(portable.read_bundle(portable.export_bundle(
        new, tmp_path / "again.tgz")))
    shutil.rmtree(cut / "agent" / "checkpoints")
    with pytest.raises(RunDirError, match="agent-only bundle is nothing without"):
        portable.export_bundle(cut, tmp_path / "none.tgz", agent_only=True)
    assert not (tmp_path / "none.tgz").exists() and not (tmp_path / "none.tgz.tmp").exists()
