"""experiments/paper_tables.py: one cell is run once, recorded with its agent, skipped when done,
and rendered with the statistics."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from experiment_scripts import load_experiment


@pytest.mark.slow
def test_cell_is_recorded_skipped_when_done_and_rendered(tmp_path, capsys):
    pt = load_experiment("paper_tables")
    out, work = tmp_path / "paper", tmp_path / "work"
    argv = ["--task", "point_mass", "--setting", "delayed", "--methods", "sac", "constraint-only",
            "--seeds", "2", "--preset", "tiny", "--out", str(out), "--work", str(work), "--",
            "--no-progress", "--episode-length", "10", "--delay", "5"]
    pt.main(argv)
    data = json.loads((out / "delayed_point_mass.json").read_text())
    first, second = data["runs"]  # one record per method, appended as each one finishes
    assert set(first["methods"]) == {"sac"} and set(second["methods"]) == {"constraint-only"}
    assert first["run"] == second["run"] and first["agent"] == second["agent"]  # one shared agent
    assert "--methods sac" in first["command"] and "--resume" not in first["command"]
    assert "--resume" in second["command"] and "--methods constraint-only" in second["command"]
    for run, m in ((first, "sac"), (second, "constraint-only")):
        assert run["commit"] and len(run["agent"]) == 2
        assert len(run["methods"][m]["final_per_seed"]) == 2
        assert m in run["stage_timing"]  # the stage's compile / steady split, for Table 10
        # The zero-action yardstick and the agent's episode lengths, one per seed, from the run.
        assert len(run["zero_action"]) == 2 and len(run["agent_eval_length"]) == 2
        assert all(1 <= n <= 10 for n in run["agent_eval_length"])
        # The method's improvement curve: its own env steps from 0 (SAC continued's counter minus
        # the agent's steps), one evaluation per chunk and seed; the last point is the final return.
        c = run["methods"][m]["curve"]
        assert len(c["eval_per_seed"]) == 2 and len(c["eval_per_seed"][0]) == len(c["env_steps"])
        assert 0 < c["env_steps"][0] < c["env_steps"][-1] <= run["improve_env_steps"]
        assert [row[-1] for row in c["eval_per_seed"]] == run["methods"][m]["final_per_seed"]
    # The method of the second record is paired with the first record's SAC continued.
    cell = pt.collect(out)["delayed"]["point_mass"]["constraint only"]
    assert cell["continued"] == first["methods"]["sac"]["final_per_seed"]
    assert cell["sac_wall_s"] == first["stage_wall_s"]["sac"]
    assert not work.exists()  # run directories are removed unless --keep
    pt.main(argv)  # both methods recorded: nothing runs, nothing is appended
    assert len(json.loads((out / "delayed_point_mass.json").read_text())["runs"]) == 2
    capsys.readouterr()
    pt.main(["--render", "--out", str(out)])
    md = capsys.readouterr().out
    row = next(ln for ln in md.splitlines() if ln.startswith("| point_mass") and "Table 2" not in ln)
    assert "±" in row and "vs agent" in row
    assert "### Table 10" in md and (out / "tables.md").exists()


def test_a_cell_cut_short_keeps_the_methods_it_finished(tmp_path, monkeypatch):
    """A device call's timeout kills the cell during its second method: the first method's
    record is already written, and the next call (same kept run directory) runs only the second,
    resuming the run instead of training a new agent."""
    pt = load_experiment("paper_tables")
    from utility_jax import run

    calls: list[list[str]] = []

    def fake_main(argv):  # stands in for the pipeline: writes what a finished run leaves behind
        calls.append(argv)
        method = argv[argv.index("--methods") + 1]
        if method == "rice" and len(calls) == 2:
            raise KeyboardInterrupt  # the timeout, in the middle of the second method
        d = tmp_path / "work" / "cell"
        (d / "agent").mkdir(parents=True, exist_ok=True)
        (d / "config.json").write_text(json.dumps({"preset": "tiny", "agent": {}}))
        label = {"sac": "SAC continued", "rice": "RICE", "lir": "LIR"}[method]
        (d / "report.json").write_text(json.dumps({
            "device": "cpu", "agent_algo": "sac", "agent_label": "SAC agent",
            "final_returns_per_seed": {"SAC agent": [1.0, 2.0], label: [3.0, 4.0]},
            "method_labels": {method: label}, "stage_wall_s": {method: 5.0},
            "stage_timing": {method: {"steady_s_per_env_step": 0.5}},
            "improve_env_steps": 10, "baseline_env_steps": 10, "method_budgets": {}}))
        return d

    monkeypatch.setattr(run, "main", fake_main)
    args = ["--task", "ant", "--methods", "sac", "rice", "--seeds", "2", "--out",
            str(tmp_path / "out"), "--work", str(tmp_path / "work"), "--name", "cell", "--keep"]
    with pytest.raises(KeyboardInterrupt):
        pt.main(args)
    runs = json.loads((tmp_path / "out" / "delayed_ant.json").read_text())["runs"]
    assert [list(r["methods"]) for r in runs] == [["sac"]]
    assert runs[0]["stage_timing"] == {"sac": {"steady_s_per_env_step": 0.5}}  # kept for Table 10
    # The next call asks for 5 seeds, but the resumed run keeps its own 2, and its record says so.
    pt.main([("5" if a == "2" else a) for a in args])
    runs = json.loads((tmp_path / "out" / "delayed_ant.json").read_text())["runs"]
    assert [list(r["methods"]) for r in runs] == [["sac"], ["rice"]]
    assert [r["seeds"] for r in runs] == [2, 2]
    assert calls[2][:2] == ["--resume", str(tmp_path / "work" / "cell")]
    assert calls[2][2:] == ["--methods", "rice"] and len(calls) == 3
    # A later call on a fresh machine (no run directory): a new agent, so its own SAC continued
    # runs first again, then only the method not yet recorded.
    shutil.rmtree(tmp_path / "work")
    pt.main(args[:5] + ["lir"] + args[5:])
    assert [c[c.index("--methods") + 1] for c in calls[3:]] == ["sac", "lir"]
    assert "--resume" not in calls[3] and calls[4][0] == "--resume"
    runs = json.loads((tmp_path / "out" / "delayed_ant.json").read_text())["runs"]
    ids = [r["run"] for r in runs]  # the run of the same --name on the new machine is another run
    assert ids[0] == ids[1] != ids[2] == ids[3] and all(i.startswith("cell-") for i in ids)


def test_cell_shows_paired_differences_and_drops_a_percentage_of_an_agent_at_zero():
    pt = load_experiment("paper_tables")
    from utility_jax.report.stats import summarise_cell

    strong = {"final": [60.0, 70.0, 80.0], "agent": [40.0, 50.0, 45.0], "continued": [41., 52., 40.]}
    txt = pt.cell_text(strong)
    s = summarise_cell(strong["final"], strong["agent"], strong["continued"])
    assert f"{s['vs_agent']['mean_diff']:+.1f} [{s['vs_agent']['ci'][0]:+.1f}" in txt
    assert "vs continued" in txt and f"({s['vs_agent']['rel_pct']:+.0f}%)" in txt
    lo, hi = s["ci95"]
    assert txt.startswith(f"70.0 ± 10.0 [{lo:.1f}, {hi:.1f}]")
    # An agent whose mean is within one std of 0: the difference stays, the percentage goes.
    weak = {"final": [27.2, -63.5, -31.2], "agent": [-6.9, 0.5, 0.0], "continued": None}
    txt = pt.cell_text(weak)
    assert "vs agent" in txt and "%" not in txt and "vs continued" not in txt
    assert pt.cell_text(weak, is_agent=True).count("[") == 1


def test_figure2_panel_title_names_its_own_seed_counts():
    """The seed count is the panel's (the one legend sits in the last panel, whose runs may
    have another count); a panel whose methods' runs differ shows the range."""
    f2 = load_experiment("figure2_curves")
    assert f2.panel_title("delayed", "hopper", {"a": {"seeds": 5}, "b": {"seeds": 5}}) \
        == "delayed hopper, 5 seeds"
    assert f2.panel_title("dense", "ant", {"a": {"seeds": 5}, "b": {"seeds": 3}}) \
        == "dense ant, 3-5 seeds"
    assert f2.panel_title("delayed", "ant", {"a": {"seeds": 1}}) == "delayed ant, 1 seed"


def test_figure2_names_each_panels_own_agent(tmp_path):
    """Tables 4-5's cells (PPO / TD3 agents) plotted beside each other: each panel's agent line
    says its algorithm, and the panels' differing labels get a legend each."""
    f2 = load_experiment("figure2_curves")
    curve = {"env_steps": [10.0, 20.0], "eval_per_seed": [[1, 2], [3, 4]]}
    for task, algo in (("ant_ppo", "ppo"), ("hopper_td3", "td3")):
        run = {"agent": [0.0, 1.0], "methods": {"sac": {
            "label": f"{algo.upper()} continued", "curve": curve}}}
        (tmp_path / f"delayed_{task}.json").write_text(json.dumps(
            {"agent_algo": algo, "runs": [run]}))
    s = f2.main(["--results", str(tmp_path), "--tasks", "ant_ppo", "hopper_td3", "--tag", "t45"])
    assert s["agent_labels"] == {"ant_ppo": "PPO agent", "hopper_td3": "TD3 agent"}
    assert f2.agent_label({}) == "SAC agent"  # Table 1's files carry no agent_algo
    assert list(s["panels"]["ant_ppo"]) == ["PPO continued"]


def test_figure2_keeps_each_methods_colour_across_panels():
    """A method cut from one panel (hopper's RICE of Table 4, session 69) does not shift the
    colours of the methods after it, and "<algo> continued" shares one colour."""
    f2 = load_experiment("figure2_curves")
    colors = f2.method_colors({
        "ant_ppo": {"PPO continued": {}, "UTILITY": {}, "RICE": {}, "SIL": {}},
        "hopper_ppo": {"PPO continued": {}, "UTILITY": {}, "SIL": {}},
        "hopper_td3": {"TD3 continued": {}, "SIL": {}, "LIR": {}}})
    assert colors == {"PPO continued": "C0", "TD3 continued": "C0", "UTILITY": "C1",
                      "RICE": "C2", "SIL": "C3", "LIR": "C4"}


def test_figure2_takes_each_methods_last_recorded_curve_and_names_missing_tasks(tmp_path):
    f2 = load_experiment("figure2_curves")
    curve = lambda rows: {"env_steps": [10.0, 20.0], "eval_per_seed": rows}  # noqa: E731
    runs = [{"agent": [0.0, 2.0], "commit": "a",
             "methods": {"sac": {"label": "SAC continued", "curve": curve([[1, 2], [3, 4]])},
                         "rice": {"label": "RICE", "curve": None}}},  # a run from before curves
            {"agent": [4.0, 6.0], "commit": "b",
             "methods": {"utility": {"label": "UTILITY", "curve": curve([[5, 7], [9, 13]])},
                         "shaping-only": {"label": "shaping only", "curve": curve([[0, 1]] * 2)}}},
            {"agent": [1.0, 1.0], "commit": "c", "zero_action": [3.0, 5.0],
             "methods": {"sac": {"label": "SAC continued", "curve": curve([[0, 0], [2, 2]])}}}]
    (tmp_path / "delayed_ant.json").write_text(json.dumps({"runs": runs}))
    ref = tmp_path / "reference_policies.json"  # used only where a run recorded no zero action
    ref.write_text(json.dumps({"episode_length": 100, "tasks": {
        "ant": {"0.0": {"return_mean": -99.0}}, "hopper": {"0.0": {"return_mean": 97.0}}}}))
    s = f2.main(["--results", str(tmp_path), "--tasks", "hopper", "ant", "--reference", str(ref)])
    assert s["zero_action"] == {"ant": {"value": 4.0, "source": "this run's evaluation episodes"}}
    assert s["missing"] == ["hopper"] and list(s["panels"]) == ["ant"]
    ant = s["panels"]["ant"]
    # RICE recorded no curve; shaping only is not one of Figure 2's (Table 1's) methods.
    assert list(ant) == ["SAC continued", "UTILITY"]
    assert ant["SAC continued"]["commit"] == "c" and ant["SAC continued"]["mean"] == [1.0, 1.0]
    assert ant["UTILITY"]["mean"] == [7.0, 10.0]
    assert np.allclose(ant["UTILITY"]["std"], [np.std([5, 9], ddof=1), np.std([7, 13], ddof=1)])
    assert ant["UTILITY"]["agent_mean"] == 5.0
    assert (tmp_path / "figure2_delayed.png").stat().st_size > 0
    assert json.loads((tmp_path / "figure2_delayed.json").read_text())["missing"] == ["hopper"]
    assert s["titles"] == {"ant": "delayed ant, 2 seeds"}
    # Tables 2-3's variants get their own figure, in the order asked for, under their own name.
    s = f2.main(["--results", str(tmp_path), "--tasks", "ant", "--reference", str(ref),
                 "--methods", "shaping-only", "sac", "--tag", "ablation"])
    assert list(s["panels"]["ant"]) == ["shaping only", "SAC continued"]
    assert s["panels"]["ant"]["shaping only"]["mean"] == [0.0, 1.0]
    assert (tmp_path / "figure2_delayed_ablation.png").stat().st_size > 0
    assert json.loads((tmp_path / "figure2_delayed.json").read_text())["panels"]["ant"].keys() \
        == {"SAC continued", "UTILITY"}  # the Table 1 figure is left as it was
    with pytest.raises(ValueError, match="unknown method"):
        f2.main(["--results", str(tmp_path), "--methods", "utilty"])
    runs[2].pop("zero_action")  # an old run: the line comes from the reference file instead
    (tmp_path / "delayed_ant.json").write_text(json.dumps({"runs": runs}))
    s = f2.main(["--results", str(tmp_path), "--tasks", "ant", "--reference", str(ref)])
    assert s["zero_action"]["ant"] == {"value": -99.0, "source": str(ref)}
    s = f2.main(["--results", str(tmp_path), "--tasks", "ant", "--reference", str(tmp_path / "x")])
    assert s["zero_action"] == {}  # no reference file: no line, no error
    with pytest.raises(SystemExit, match="no recorded curves"):
        f2.main(["--results", str(tmp_path), "--setting", "dense"])


def test_render_shows_the_zero_action_column_only_where_a_run_recorded_it(tmp_path):
    pt = load_experiment("paper_tables")
    run = {"agent": [1.0, 3.0], "commit": "a", "device": "cpu", "command": "c",
           "stage_wall_s": {"sac": 2.0},
           "methods": {"sac": {"label": "SAC continued", "final_per_seed": [2.0, 4.0],
                               "wall_s": 2.0}}}
    f = tmp_path / "delayed_ant.json"
    f.write_text(json.dumps({"task": "ant", "setting": "delayed", "runs": [run]}))
    assert pt.ZERO_ACTION not in pt.render(tmp_path)  # an old run: no column
    f.write_text(json.dumps({"task": "ant", "setting": "delayed",
                             "runs": [{**run, "zero_action": [80.0, 90.0]}]}))
    md = pt.render(tmp_path).splitlines()
    header = next(ln for ln in md if ln.startswith("| task |"))
    cols = [c.strip() for c in header.strip("|").split("|")]
    assert cols[:3] == ["task", "SAC agent", pt.ZERO_ACTION]
    row = next(ln for ln in md if ln.startswith("| ant |"))
    zero_cell = row.strip("|").split("|")[2]
    assert zero_cell.strip().startswith("85.0 ± 7.1") and "vs agent" not in zero_cell


def _utility_run(run_id, agent, extra=None):
    return {"run": run_id, "seeds": len(agent), "agent": agent, "commit": "a", "device": "cpu",
            "command": "c", "stage_wall_s": {"utility": 2.0}, **(extra or {}),
            "methods": {"utility": {"label": "UTILITY", "final_per_seed": [0.0] * len(agent),
                                    "wall_s": 2.0}}}


def test_add_explanations_fills_old_records_and_render_shows_pi_hat_of_the_latest_run(tmp_path):
    """Records from before explanation_per_seed get it from the run directory whose
    paper_run_id is theirs (other runs and complete records untouched); the pi_hat column shows
    the latest run's, paired with its agent, and is dropped when the latest run has none."""
    pt = load_experiment("paper_tables")
    out, runs = tmp_path / "paper", tmp_path / "runs"
    out.mkdir()
    done = {"explanation_per_seed": {"pi_hat_return": [5.0, 6.0]}}
    f = out / "delayed_ant.json"
    f.write_text(json.dumps({"task": "ant", "setting": "delayed", "runs": [
        _utility_run("old-1", [1.0, 3.0], done), _utility_run("other-2", [1.0, 3.0]),
        _utility_run("new-3", [10.0, 30.0])]}))
    curve = {"env_steps": [100.0, 200.0], "eval_per_seed": [[1.0, 2.0], [3.0, 4.0]]}
    assert pt.PI_HAT not in pt.render(out)  # the latest run has no explanation numbers
    data = json.loads(f.read_text())
    data["runs"][2]["methods"]["utility"]["curve"] = curve
    f.write_text(json.dumps(data))
    d = runs / "new" / "delayed_ant_s2"
    for seed, ret in enumerate([12.0, 20.0]):
        (d / "explain" / f"seed{seed}").mkdir(parents=True)
        (d / "explain" / f"seed{seed}" / "explanation.json").write_text(
            json.dumps({"metrics": {"pi_hat_return": ret, "q_r2_heldout": 0.5, "note": "x"}}))
    (d / "paper_run_id").write_text("new-3")
    assert pt.add_explanations(out, [runs]) == 1
    recs = json.loads(f.read_text())["runs"]
    assert recs[0]["explanation_per_seed"] == done["explanation_per_seed"]
    assert "explanation_per_seed" not in recs[1]
    assert recs[2]["explanation_per_seed"] == {"pi_hat_return": [12.0, 20.0],
                                               "q_r2_heldout": [0.5, 0.5]}
    assert pt.add_explanations(out, [runs]) == 0  # done once
    md = pt.render(out).splitlines()
    header = next(ln for ln in md if ln.startswith("| task |"))
    cols = [c.strip() for c in header.strip("|").split("|")]
    assert cols[:3] == ["task", "SAC agent", pt.PI_HAT]
    cell = next(ln for ln in md if ln.startswith("| ant |")).strip("|").split("|")[2]
    # 16.0 ± 5.7; paired with the agent (10, 30): differences +2 and -10.
    assert cell.strip().startswith("16.0 ± 5.7") and "-4.0" in cell and "vs continued" not in cell
    # The start table: agent 20, pi_hat 16, UTILITY's first evaluation (1 + 3) / 2 -> final 0.
    start = md[md.index(next(ln for ln in md if ln.startswith("### Where UTILITY"))):]
    assert "after 100 env steps" in start[0]
    assert "| delayed ant | 20.0 | 16.0 | 2.0 → 0.0 |" in start


def test_table10_adds_the_steady_ratio_where_the_runs_recorded_stage_timing(tmp_path):
    """Table 10 divides each stage's wall time by its run's SAC continued's; where both records
    carry `stage_timing`, it also gives the ratio per env step of the chunks after the first
    (compile excluded), which a short budget's compile would otherwise hide."""
    pt = load_experiment("paper_tables")

    def record(method, label, wall, steady, run="r-1"):
        timing = {method: {"steady_s_per_env_step": steady}} if steady else {}
        return {"agent": [1.0, 3.0], "commit": "a", "device": "gpu", "command": "c", "run": run,
                "stage_wall_s": {method: wall}, "stage_timing": timing,
                "methods": {method: {"label": label, "final_per_seed": [2.0, 4.0],
                                     "wall_s": wall}}}

    runs = [record("sac", "SAC continued", 50.0, 2e-5), record("rice", "RICE", 150.0, 5e-5),
            record("sil", "SIL", 75.0, None)]
    (tmp_path / "delayed_ant.json").write_text(
        json.dumps({"task": "ant", "setting": "delayed", "runs": runs}))
    md = pt.render(tmp_path).splitlines()
    i = next(k for k, ln in enumerate(md) if ln.startswith("### Table 10"))
    cols = [c.strip() for c in md[i + 2].strip("|").split("|")]
    cells = dict(zip(cols, (c.strip() for c in md[i + 4].strip("|").split("|")), strict=True))
    assert cells["RICE"] == "3.00x (steady 2.50x)"
    assert cells["SIL"] == "1.50x"  # no stage_timing recorded: the wall ratio alone
    assert cells["SAC continued"] == "1.00x (steady 1.00x)"


def test_render_puts_the_papers_row_under_ours_where_its_text_has_one(tmp_path):
    """Under each of our task rows, the paper's row of the same table and task (its Table 7
    holds two settings, so a T=1000 row is looked up by setting), with its change over its own
    agent; a table whose numbers the paper's text lacks says so instead."""
    pt = load_experiment("paper_tables")

    def results(setting, task, methods):
        rec = {"agent": [1.0, 3.0], "commit": "a", "device": "cpu", "command": "c", "run": "r",
               "stage_wall_s": {}, "methods": {
                   m: {"label": label, "final_per_seed": [2.0, 4.0], "wall_s": None}
                   for m, label in methods.items()}}
        (tmp_path / f"{setting}_{task}.json").write_text(
            json.dumps({"task": task, "setting": setting, "runs": [rec]}))

    results("delayed", "hopper", {"sac": "SAC continued", "shaping-only": "shaping only"})
    results("delayed1000", "ant", {"utility": "UTILITY"})
    md = pt.render(tmp_path).splitlines()

    def table(title):
        i = md.index(f"### {title}")
        j = next((k for k in range(i + 1, len(md)) if md[k].startswith("### ")), len(md))
        return md[i:j]

    def cells(rows, first):
        row = next(ln for ln in rows if ln.startswith(f"| {first} |"))
        return [c.strip() for c in row.strip("|").split("|")][1:]

    t3 = table("Table 3 (fidelity, delayed)")  # SAC agent, shaping only, ... RICE+constraint
    ours, paper = cells(t3, "hopper"), cells(t3, "*paper*, hopper")
    assert len(ours) == len(paper) == 5 and ours[1].startswith("3.0 ± 1.4")
    assert paper[0] == "192.90 ± 27.18"  # the paper's SAC agent, no change over itself
    assert paper[1] == "289.10 ± 18.41<br>+50% vs its agent"  # (289.10 - 192.90) / 192.90
    assert paper[4] == "181.45 ± 12.11<br>-6% vs its agent"
    t1 = table("Table 1 (delayed reward, T=100)")
    assert not any(ln.startswith("| *paper*") for ln in t1)
    assert any("has no numbers for these rows" in ln for ln in t1)
    t7 = table("Table 7 (delayed reward, T=1000)")  # SAC agent, SAC continued, UTILITY, RICE, ...
    paper = cells(t7, "*paper*, ant")
    assert paper[:3] == ["3652.85 ± 59.70", "—", "4929.14 ± 74.26<br>+35% vs its agent"]


def test_a_ppo_agents_cell_goes_to_its_own_file_and_table(tmp_path, monkeypatch):
    """Tables 4-5: ``--agent-algo ppo`` trains a PPO agent (passed to a new run only), records
    to ``<setting>_<task>_ppo.json`` with the PPO labels, and renders as Table 4 with a "PPO
    agent" column, apart from the SAC agents' tables; a SAC-only method is refused."""
    pt = load_experiment("paper_tables")
    from utility_jax import run

    calls: list[list[str]] = []

    def fake_main(argv):
        calls.append(argv)
        method = argv[argv.index("--methods") + 1]
        d = tmp_path / "work" / "cell"
        (d / "agent").mkdir(parents=True, exist_ok=True)
        (d / "config.json").write_text(json.dumps({"preset": "tiny", "agent": {}}))
        label = {"sac": "PPO continued", "rice": "RICE"}[method]
        (d / "report.json").write_text(json.dumps({
            "device": "cpu", "agent_algo": "ppo", "agent_label": "PPO agent",
            "final_returns_per_seed": {"PPO agent": [1.0, 3.0],
                                       label: {"sac": [2.0, 6.0], "rice": [3.0, 9.0]}[method]},
            "method_labels": {method: label}, "stage_wall_s": {method: 4.0},
            "improve_env_steps": 10, "baseline_env_steps": 10, "method_budgets": {}}))
        return d

    monkeypatch.setattr(run, "main", fake_main)
    out = tmp_path / "out"
    args = ["--task", "ant", "--agent-algo", "ppo", "--seeds", "2", "--out", str(out), "--work",
            str(tmp_path / "work"), "--name", "cell", "--keep", "--methods"]
    pt.main(args + ["sac", "rice"])
    assert calls[0][calls[0].index("--agent-algo") + 1] == "ppo" and calls[1][0] == "--resume"
    assert "--agent-algo" not in calls[1]  # the resumed run's config fixes the algorithm
    assert not (out / "delayed_ant.json").exists()
    data = json.loads((out / "delayed_ant_ppo.json").read_text())
    assert data["agent_algo"] == "ppo"
    assert [r["methods"][m]["label"] for r, m in zip(data["runs"], ("sac", "rice"), strict=True)] \
        == ["PPO continued", "RICE"]
    md = pt.render(out).splitlines()
    assert not any(ln.startswith("### Table 1 ") for ln in md)
    i = md.index("### Table 4 (PPO agent, delayed)")
    assert md[i + 2].startswith("| task | PPO agent | PPO continued | UTILITY | RICE |")
    row = [c.strip() for c in md[i + 4].strip("|").split("|")]
    assert row[0] == "ant" and row[1].startswith("2.0 ± 1.4") and row[3] == "—"  # no UTILITY
    assert row[2].startswith("4.0 ± 2.8") and "vs continued" not in row[2]
    assert row[4].startswith("6.0 ± 4.2") and "+4.0 [+2.0, +6.0] vs agent" in row[4]
    assert "+2.0 [+1.0, +3.0] vs continued" in row[4]  # paired with its run's PPO continued
    with pytest.raises(ValueError, match="SAC agents"):
        pt.main(args + ["rice-constraint"])


class _FakeProcess:
    """Stands in for one method's process in `_run_concurrently`: it finishes at its second
    poll, having done what the real one leaves behind (the agent, the explanation, a record).
    The process that trains the agent (the first, in the run directory itself) writes it at its
    first poll and finishes at its fourth, as the real one goes on with its method."""

    def __init__(self, method, cmd, world):
        self.method, self.cmd, self.world, self.polls, self.returncode = method, cmd, world, 0, None
        self.trains_agent = not (world["work"] / "cell" / "config.json").exists()

    def _train_agent(self):
        run_dir = self.world["work"] / "cell"
        if self.world.get("agent_fails"):
            return
        (run_dir / "agent" / "checkpoints" / "00000002").mkdir(parents=True, exist_ok=True)
        (run_dir / "agent" / "metrics.jsonl").write_text("{}\n")
        (run_dir / "config.json").write_text(json.dumps({"seeds": 2, "seed": 0}))
        (run_dir / "agent" / "evaluation.json").write_text("{}")

    def _finish(self):
        w, m = self.world, self.method
        if m in ("utility", "constraint-only"):  # a UTILITY variant explains, once
            dirs = [w["work"] / f"cell+{m}" / "explain" / f"seed{i}" for i in (0, 1)]
            if not all((d / "explanation.json").exists() for d in dirs):
                w["explained"].append(m)
            for d in dirs:
                if not (d / "explanation.json").exists():
                    (d / "explanation_state" / "00000000").mkdir(parents=True)
                    (d / "explanation_state" / "00000000" / "meta.json").write_text("{}")
                    (d / "explanation.json").write_text("{}")
        self.returncode = 1 if m == w["fail"] or (self.trains_agent and w.get("agent_fails")) \
            else 0

    def poll(self):
        self.polls += 1
        if self.trains_agent and self.polls == 1:
            self._train_agent()
        if self.polls >= (4 if self.trains_agent else 2) and self.returncode is None:
            self.world["running"].discard(self.method)
            self._finish()
        return self.returncode

    def wait(self):
        while self.poll() is None:
            pass
        return self.returncode

    def terminate(self):
        pass


def test_jobs_runs_the_first_method_alone_then_the_others_at_once_in_lanes(tmp_path,
                                                                            monkeypatch):
    """``--jobs``: the first method trains the agent alone; once the agent exists, up to
    ``jobs`` methods run at once (the first, going on with its method, among them), each other
    in a lane that links the agent; the UTILITY variants wait for the explanation, which one of
    them computes; a failed method is named and the others still run."""
    pt = load_experiment("paper_tables")
    monkeypatch.setattr(pt.time, "sleep", lambda s: None)
    work = tmp_path / "work"
    world = {"work": work, "running": set(), "explained": [], "fail": "sil", "starts": []}

    def fake_spawn(cmd, log, env):
        m = cmd[cmd.index("--methods") + 1]
        name = cmd[cmd.index("--name") + 1]
        world["starts"].append((m, name, int(cmd[cmd.index("--concurrent") + 1]),
                                sorted(world["running"]), log is None,
                                env.get("XLA_PYTHON_CLIENT_PREALLOCATE")))
        if log is not None:
            log.write_text(f"{m} output\n")
        world["running"].add(m)
        return _FakeProcess(m, cmd, world)

    monkeypatch.setattr(pt, "_spawn", fake_spawn)
    monkeypatch.delenv("XLA_PYTHON_CLIENT_PREALLOCATE", raising=False)
    args = ["--task", "ant", "--seeds", "2", "--out", str(tmp_path / "out"), "--work", str(work),
            "--name", "cell", "--keep", "--jobs", "4", "--methods", "sac", "utility",
            "constraint-only", "rice", "sil"]
    with pytest.raises(SystemExit, match="failed: sil"):
        pt.main(args)
    starts = world["starts"]
    # constraint-only waits for the explanation; the methods after it, which need none, do not.
    assert [s[0] for s in starts] == ["sac", "utility", "rice", "sil", "constraint-only"]
    sac, *lanes = starts
    assert sac[1:5] == ("cell", 4, [], True)  # alone, in the run itself, its output here
    assert sac[5] == "false"  # it goes on beside the lanes: no process preallocates
    assert "sac" in lanes[0][3] and "sac" in lanes[1][3]  # lanes started while it went on
    for m, name, concurrent, others, to_this_log, prealloc in lanes:
        assert name == f"cell+{m}" and concurrent == 4 and len(others) < 4 and not to_this_log
        assert prealloc == "false"  # several processes share the device's memory
        assert (work / f"{name}.log").read_text() == f"{m} output\n"
    # The explanation was computed once, by the first variant, and only then did the second
    # variant start.
    assert world["explained"] == ["utility"]
    assert "utility" not in next(s for s in lanes if s[0] == "constraint-only")[3]
    lane = work / "cell+rice"
    assert (lane / "agent" / "checkpoints").resolve() == (work / "cell" / "agent" /
                                                          "checkpoints").resolve()
    assert (lane / "agent" / "checkpoints").is_symlink()
    assert not (lane / "agent" / "metrics.jsonl").is_symlink()  # rewritten on resume: a copy
    assert (work / "cell" / "paper_run_id").read_text() == (lane / "paper_run_id").read_text()
    # A lane left without its config.json (cut while being made) is made again.
    (lane / "config.json").unlink()
    (lane / "stray").write_text("x")
    pt.make_lane(work / "cell", lane)
    assert (lane / "config.json").exists() and not (lane / "stray").exists()


def test_table10_leaves_out_methods_that_ran_at_once(tmp_path):
    """Wall times of methods that shared the device (``concurrent`` > 1) are not Table 10
    ratios; a lone run's still are, also after a later run of the same methods at once."""
    pt = load_experiment("paper_tables")

    def rec(run, method, concurrent, wall):
        return {"run": run, "commit": "x", "device": "gpu", "command": "c", "agent": [0.0, 1.0],
                "stage_wall_s": {method: wall}, "concurrent": concurrent,
                "methods": {method: {"label": {"sac": "SAC continued", "rice": "RICE"}[method],
                                     "final_per_seed": [1.0, 2.0], "wall_s": wall}}}

    out = tmp_path / "out"
    out.mkdir()
    (out / "delayed_ant.json").write_text(json.dumps({
        "task": "ant", "setting": "delayed", "runs": [rec("a", "sac", 1, 10.0),
                                                      rec("a", "rice", 8, 30.0)]}))
    (out / "delayed_hopper.json").write_text(json.dumps({
        "task": "hopper", "setting": "delayed", "runs": [rec("b", "sac", 1, 10.0),
                                                         rec("b", "rice", 1, 30.0)]}))
    md = pt.render(out).splitlines()
    i = next(i for i, ln in enumerate(md) if ln.startswith("### Table 10"))
    ant = next(ln for ln in md[i:] if ln.startswith("| delayed ant"))
    hopper = next(ln for ln in md[i:] if ln.startswith("| delayed hopper"))
    assert "run with others at once" in ant and "3.00x" not in ant
    assert "3.00x" in hopper and "run with others" not in hopper

    # A later run of hopper's methods at once: Tables 1-3 show its returns, Table 10 keeps the
    # earlier lone run's ratio, labelled with its seeds and commit.
    later = [rec("c", "sac", 9, 50.0), rec("c", "rice", 9, 60.0)]
    for r in later:
        r["commit"] = "y"
        r["methods"][next(iter(r["methods"]))]["final_per_seed"] = [7.0, 9.0]
    d = json.loads((out / "delayed_hopper.json").read_text())
    (out / "delayed_hopper.json").write_text(json.dumps({**d, "runs": d["runs"] + later}))
    md = pt.render(out).splitlines()
    t1 = next(ln for ln in md if ln.startswith("| hopper"))
    assert "8.0 ± 1.4" in t1
    i = next(i for i, ln in enumerate(md) if ln.startswith("### Table 10"))
    hopper = next(ln for ln in md[i:] if ln.startswith("| delayed hopper"))
    assert "3.00x (2 seeds, commit x: an earlier lone run)" in hopper
    assert "1.20x" not in hopper and "run with others" not in hopper


def test_merge_appends_a_device_calls_records_once_and_refuses_another_cells(tmp_path):
    """``--merge`` adds a fetched call's new records to results, skips those already there (a
    second merge adds nothing), creates a missing file with the source's header, ignores JSON
    that is not a results file, and refuses a file whose setting differs."""
    pt = load_experiment("paper_tables")

    def rec(run, method):
        return {"run": run, "agent": [0.0, 1.0], "methods": {method: {
            "label": {"sac": "SAC continued", "rice": "RICE"}[method],
            "final_per_seed": [1.0, 2.0], "wall_s": 1.0}}}

    def results(task, runs, delay=20):
        return {"task": task, "setting": "delayed", "agent_algo": "sac", "delay": delay,
                "episode_length": 100, "runs": runs}

    out, call = tmp_path / "results", tmp_path / "call" / "paper"
    out.mkdir()
    call.mkdir(parents=True)
    (out / "delayed_ant.json").write_text(json.dumps(results("ant", [rec("a", "sac")])))
    (call / "delayed_ant.json").write_text(json.dumps(results(
        "ant", [rec("a", "sac"), rec("b", "sac"), rec("b", "rice")])))
    (call / "delayed_hopper.json").write_text(json.dumps(results("hopper", [rec("c", "sac")])))
    (call / "figure2_delayed.json").write_text(json.dumps({"curves": {}}))

    assert pt.merge([call], out) == {"delayed_ant.json": 2, "delayed_hopper.json": 1}
    ant = json.loads((out / "delayed_ant.json").read_text())
    assert [(r["run"], list(r["methods"])) for r in ant["runs"]] == [
        ("a", ["sac"]), ("b", ["sac"]), ("b", ["rice"])]
    hopper = json.loads((out / "delayed_hopper.json").read_text())
    assert {k: hopper[k] for k in pt.HEADER_KEYS} == {k: v for k, v in results(
        "hopper", []).items() if k != "runs"}
    assert not (out / "figure2_delayed.json").exists()
    assert pt.merge([call / "delayed_ant.json"], out) == {"delayed_ant.json": 0}
    assert len(json.loads((out / "delayed_ant.json").read_text())["runs"]) == 3

    other = tmp_path / "delayed_ant.json"
    other.write_text(json.dumps(results("ant", [rec("d", "sac")], delay=0)))
    with pytest.raises(SystemExit, match="differ in delay"):
        pt.merge([other], out)
    assert len(json.loads((out / "delayed_ant.json").read_text())["runs"]) == 3


def test_merge_keeps_probe_runs_out_of_the_paper_tables(tmp_path, monkeypatch, capsys):
    """A record with a probe option set (--theta-lr, ..., --irl-iterations) is refused into the
    paper tables' folder, whose runs are at the defaults, and merges into a folder of its own."""
    from utility_jax import run

    pt = load_experiment("paper_tables")
    assert set(pt.PROBE_OPTIONS) == set(run.IMPROVE_OPTIONS) | set(run.ML_IRL_FIELDS)
    paper = tmp_path / "results" / "paper"
    monkeypatch.setattr(pt, "PAPER_OUT", paper)

    def results(**opts):
        return {"task": "ant", "setting": "delayed", "agent_algo": "sac", "delay": 20,
                "episode_length": 100, "runs": [{"run": "p", "agent": [0.0], **opts, "methods": {
                    "sac": {"label": "SAC continued", "final_per_seed": [1.0], "wall_s": 1.0}}}]}

    call = tmp_path / "call"
    call.mkdir()
    (call / "delayed_ant.json").write_text(json.dumps(results(theta_lr=None,
                                                              irl_iterations=120)))
    with pytest.raises(SystemExit, match="irl_iterations set.*--out results/PROBE"):
        pt.merge([call], paper)
    assert not (paper / "delayed_ant.json").exists()
    assert pt.merge([call], tmp_path / "results" / "irl_budget") == {"delayed_ant.json": 1}
    (call / "delayed_ant.json").write_text(json.dumps(results(theta_lr=None)))
    assert pt.merge([call], paper) == {"delayed_ant.json": 1}  # at the defaults
    for probe in (["--irl-iterations", "3"], ["--theta-lr=1e-4"], ["--irl-objective", "episode"],
                  ["--irl-reward-lr", "1e-4"], ["--irl-reward-init-scale", "0"]):
        with pytest.raises(SystemExit):  # before any run: a probe needs a folder of its own
            pt.main(["--task", "point_mass", "--out", str(paper), "--work", str(tmp_path / "w"),
                     "--", *probe])
        assert "makes a probe, not a paper-table run" in capsys.readouterr().err
    assert not (tmp_path / "w").exists()


def test_merge_takes_a_header_field_an_older_file_lacks_from_its_records(tmp_path):
    """A results file from before ``agent_algo`` was a header field (session 36's delayed ant)
    takes it from its records: a SAC call merges into it and the header is written; a file whose
    records are of another algorithm still refuses it."""
    pt = load_experiment("paper_tables")

    def rec(run, algo):
        return {"run": run, "agent_algo": algo, "agent": [0.0], "methods": {"sac": {
            "label": "SAC continued", "final_per_seed": [1.0], "wall_s": 1.0}}}

    def results(runs, **header):
        return {"task": "ant", "setting": "delayed", "delay": 20, "episode_length": 100,
                **header, "runs": runs}

    out, call = tmp_path / "results", tmp_path / "call.json"
    out.mkdir()
    (out / "delayed_ant.json").write_text(json.dumps(results([rec("a", "sac")])))
    call.write_text(json.dumps(results([rec("b", "sac")], agent_algo="sac")))
    call = call.rename(tmp_path / "delayed_ant.json")
    assert pt.merge([call], out) == {"delayed_ant.json": 1}
    merged = json.loads((out / "delayed_ant.json").read_text())
    assert merged["agent_algo"] == "sac" and [r["run"] for r in merged["runs"]] == ["a", "b"]

    (out / "delayed_ant.json").write_text(json.dumps(results([rec("a", "ppo")])))
    with pytest.raises(SystemExit, match="differ in agent_algo"):
        pt.merge([call], out)


def test_jobs_stops_when_the_first_method_fails_before_the_agent_exists(tmp_path,
                                                                         monkeypatch):
    """With no agent no other method can run: a first method that fails before training it
    ends the cell at once, named, with no lane started."""
    pt = load_experiment("paper_tables")
    monkeypatch.setattr(pt.time, "sleep", lambda s: None)
    work = tmp_path / "work"
    world = {"work": work, "running": set(), "explained": [], "fail": None, "starts": [],
             "agent_fails": True}

    def fake_spawn(cmd, log, env):
        world["starts"].append(cmd[cmd.index("--methods") + 1])
        return _FakeProcess(world["starts"][-1], cmd, world)

    monkeypatch.setattr(pt, "_spawn", fake_spawn)
    with pytest.raises(SystemExit, match="failed: sac .*before the agent was trained"):
        pt.main(["--task", "ant", "--seeds", "2", "--out", str(tmp_path / "out"), "--work",
                 str(work), "--name", "cell", "--keep", "--jobs", "3", "--methods", "sac",
                 "rice", "sil"])
    assert world["starts"] == ["sac"]


def test_table10_step_costs_render_each_methods_ratio_and_ricess_explanation(tmp_path):
    """Step-cost records (benchmarks/improve_step_cost.py) become Table 10's steady rows: a
    per-method record gives every method's ratio and RICE's init in SAC chunks, a record from
    before the per-method table gives UTILITY's ratio alone, a partial one says so, and a file
    without a task is skipped."""
    pt = load_experiment("paper_tables")
    new = {"task": "hopper", "device": "H100", "seeds": 5, "commit": "abc1234",
           "timed_chunks": 4, "timed_chunks_done": 4, "partial": False,
           "steady_ratio_utility_vs_sac_continued": 1.1,
           "methods": {"sac": {"chunk_median_s": 2.0, "steady_ratio_vs_sac_continued": 1.0},
                       "utility": {"steady_ratio_vs_sac_continued": 1.1},
                       "rice": {"steady_ratio_vs_sac_continued": 1.25, "init_s": 30.0},
                       "lir": {"steady_ratio_vs_sac_continued": 1.5}}}
    old = {"task": "ant", "device": "H200", "seeds": 3, "commit": "c9d64af", "timed_chunks": 4,
           "steady_ratio_utility_vs_sac_continued": 1.2877}
    part = dict(old, task="walker2d", partial=True, timed_chunks_done=2)
    for name, rec in (("a_new.json", new), ("b_old.json", old), ("c_part.json", part),
                      ("d_other.json", {"rows": []})):
        (tmp_path / name).write_text(json.dumps(rec))
    lines = pt.step_cost_table(sorted(tmp_path.glob("*.json")))
    header = next(x for x in lines if x.startswith("| task"))
    assert header.split(" | ")[5:9] == ["UTILITY", "RICE", "LIR", "RICE's explanation (init)"]
    rows = [x for x in lines if x.startswith("| ") and not x.startswith("| task")]
    assert len(rows) == 3
    assert "| 4 of 4 | 1.10x | 1.25x | 1.50x | 30.0 s (15.0 SAC chunks) |" in rows[0]
    assert "| 1.29x | — | — | — |" in rows[1]
    assert "2 of 4 (partial)" in rows[2]
    assert pt.step_cost_table([]) == []
    assert pt.step_cost_table([tmp_path / "d_other.json"]) == []


def test_the_paper_folder_renders_the_repositorys_step_cost_records():
    """`render` of the paper folder finds the committed step-cost records (at least hopper's
    0.88x of session 49)."""
    pt = load_experiment("paper_tables")
    paths = pt.step_cost_paths()
    assert any(p.name == "improve_step_cost_hopper_h100_s49.json" for p in paths)
    assert "0.88x" in "\n".join(pt.step_cost_table(paths))
