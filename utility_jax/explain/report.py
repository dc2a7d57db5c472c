"""The explanation report: ``explanation.json``, pictures, and a viewer of a demonstration.

Everything here runs on the host on small, already computed arrays (no env steps).

Files written into the output directory:

* ``explanation.json``: summary metrics, the rescaling of r_hat, the cost parameters, and one record
  per pair of C (rank, trajectory, step, l, state, action, best candidate a', Q_omega of both,
  dense r and rescaled r_hat at the pair).
* ``rewards.png``: along the first demonstrations, the dense ground-truth reward r, the rescaled
  r_hat and the delayed reward actually paid (high-level explanation: where r_hat disagrees with r).
* ``misleading.png``: l(s_t, a_t) along every demonstration, the pairs of C marked with their rank.
* ``trajectories.png``: the demonstrations in the plane (point_mass: the position; Brax/MJX tasks:
  the x-y path of the root body), the pairs of C marked, with the agent's action a and the best
  candidate a' drawn as arrows where the first two action dims are a velocity in that plane
  (point_mass) and as markers otherwise.
* ``irl_curve.png``: pi_hat's return over the ML-IRL iterations against the agent's return.
* ``demo_viewer.html`` (Brax/MJX tasks): ``brax.io.html`` viewer of the demonstration holding the
  most misleading pair, with a panel listing the misleading steps of that trajectory (click one to
  jump there; the current step is shown, highlighted while it is a misleading one).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np


def _np(x) -> np.ndarray:
    return np.asarray(x)


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def to_jsonable(x: Any) -> Any:
    """Arrays and numpy scalars to lists / floats, recursively (NaN/inf to None)."""
    if isinstance(x, dict):
        return {str(k): to_jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [to_jsonable(v) for v in x]
    if hasattr(x, "shape") or isinstance(x, (np.floating, np.integer, float, int, bool)):
        a = np.asarray(x)
        if a.dtype == bool:
            return a.tolist()
        if np.issubdtype(a.dtype, np.integer):
            return a.tolist()
        a = a.astype(np.float64)
        if a.ndim == 0:
            v = float(a)
            return v if np.isfinite(v) else None
        return [to_jsonable(v) for v in a]
    return x


def pair_records(pairs, demos, r_hat_scaled: np.ndarray) -> list[dict]:
    """One JSON record per real pair of C (most misleading first)."""
    ok = _np(pairs.ok)
    dense = _np(demos.dense_reward)
    recs = []
    for k in range(ok.shape[0]):
        if ok[k] <= 0:
            continue
        j, t = int(_np(pairs.traj)[k]), int(_np(pairs.step)[k])
        recs.append({
            "rank": len(recs) + 1,
            "trajectory": j,
            "step": t,
            "level": float(_np(pairs.level)[k]),
            "state": _np(pairs.obs)[k].astype(float).tolist(),
            "action": _np(pairs.action)[k].astype(float).tolist(),
            "best_action": _np(pairs.best_action)[k].astype(float).tolist(),
            "q_action": float(_np(pairs.q_action)[k]),
            "q_best_action": float(_np(pairs.q_best)[k]),
            "reward": float(dense[j, t]),
            "r_hat_scaled": float(r_hat_scaled[j, t]),
        })
    return recs


def write_explanation_json(path: Path, *, task: str, pairs, demos, r_hat_scaled, metrics: dict,
                           reward_scale, cost_params, config: dict | None = None,
                           pair_extras: dict | None = None) -> dict:
    """Write ``explanation.json`` and return its content; ``pair_extras`` maps a field name to a
    [K] array added to every pair's record (e.g. the Monte-Carlo fidelity check)."""
    doc = {
        "task": task,
        "num_trajectories": int(demos.num_trajectories),
        "trajectory_length": int(demos.length),
        "top_k": int(_np(pairs.ok).shape[0]),
        "metrics": to_jsonable(metrics),
        "reward_scale": {"scale": float(_np(reward_scale.scale)),
                         "shift": float(_np(reward_scale.shift))},
        "cost": {"c_max": float(_np(cost_params.c_max)),
                 "bandwidth": float(_np(cost_params.bandwidth)),
                 "cutoff": float(_np(cost_params.cutoff))},
        "pairs": pair_records(pairs, demos, _np(r_hat_scaled)),
    }
    for name, vals in (pair_extras or {}).items():
        for rec in doc["pairs"]:
            rec[name] = float(_np(vals)[rec["rank"] - 1])
    if config is not None:
        doc["config"] = to_jsonable(config)
    Path(path).write_text(json.dumps(doc, indent=1))
    return doc


def plot_rewards(path: Path, demos, r_hat_scaled, pairs=None, max_trajectories: int = 4) -> None:
    """r vs rescaled r_hat along the first ``max_trajectories`` demonstrations."""
    plt = _plt()
    m = min(int(demos.num_trajectories), max_trajectories)
    valid, dense, delayed = _np(demos.valid), _np(demos.dense_reward), _np(demos.reward)
    rh = _np(r_hat_scaled)
    fig, axes = plt.subplots(m, 1, figsize=(9, 2.3 * m), sharex=True, squeeze=False)
    for j in range(m):
        ax = axes[j, 0]
        t = np.nonzero(valid[j] > 0)[0]
        ax.plot(t, dense[j, t], color="tab:blue", lw=1.5, label="r (dense ground truth)")
        ax.plot(t, rh[j, t], color="tab:orange", lw=1.5, label="r_hat rescaled")
        paid = t[delayed[j, t] != 0]
        if paid.size:
            ax2 = ax.twinx()
            ax2.vlines(paid, 0, delayed[j, paid], color="tab:gray", alpha=0.5, lw=3,
                       label="delayed r paid")
            ax2.set_ylabel("delayed r", color="tab:gray", fontsize=8)
            ax2.tick_params(axis="y", labelsize=7, colors="tab:gray")
        if pairs is not None:
            sel = (_np(pairs.ok) > 0) & (_np(pairs.traj) == j)
            for s in _np(pairs.step)[sel]:
                ax.axvline(int(s), color="tab:red", lw=0.8, ls=":")
        ax.set_ylabel(f"traj {j}")
        if j == 0:
            ax.legend(loc="upper left", fontsize=8, ncol=2)
            ax.set_title("High-level explanation: ground-truth r vs learned r_hat (rescaled);"
                         " red dotted: misleading steps", fontsize=9)
    axes[-1, 0].set_xlabel("step t")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_levels(path: Path, level, valid, pairs) -> None:
    """l along every demonstration (one panel each) with the pairs of C marked by rank."""
    plt = _plt()
    level, valid = _np(level), _np(valid)
    m = level.shape[0]
    cols = min(m, 5)
    rows = -(-m // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 2.2 * rows), sharey=True,
                             squeeze=False)
    ok, traj, step = _np(pairs.ok) > 0, _np(pairs.traj), _np(pairs.step)
    for j in range(rows * cols):
        ax = axes[j // cols, j % cols]
        if j >= m:
            ax.axis("off")
            continue
        t = np.nonzero(valid[j] > 0)[0]
        ax.plot(t, level[j, t], color="tab:blue", lw=1)
        for rank in np.nonzero(ok & (traj == j))[0]:
            s = int(step[rank])
            ax.plot([s], [level[j, s]], "o", color="tab:red", ms=5)
            ax.annotate(str(rank + 1), (s, level[j, s]), fontsize=7, color="tab:red",
                        xytext=(2, 2), textcoords="offset points")
        ax.set_title(f"trajectory {j}", fontsize=8)
        ax.tick_params(labelsize=7)
    fig.suptitle("Low-level explanation: misleading level l(s_t, a_t); red: top-K set C (rank)",
                 fontsize=9)
    fig.supxlabel("step t", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plane_positions(env, demos) -> tuple[np.ndarray, str]:
    """[m, T, 2] positions to draw the demonstrations in a plane, and what they are."""
    ps = getattr(demos.states, "pipeline_state", None)
    x = getattr(ps, "x", None) if ps is not None and not isinstance(ps, dict) else None
    if x is not None and hasattr(x, "pos"):
        return _np(x.pos)[:, :, 0, :2], "root body x-y"
    if isinstance(ps, dict) and "pos" in ps:
        return _np(ps["pos"])[..., :2], "position"
    return _np(demos.obs)[..., :2], "observation dims 0-1"


def plot_trajectories(path: Path, env, demos, pairs, velocity_actions: bool = False) -> None:
    """The demonstrations in the plane with the pairs of C marked (see the module docstring)."""
    plt = _plt()
    pos, what = plane_positions(env, demos)
    valid = _np(demos.valid)
    fig, ax = plt.subplots(figsize=(6, 6))
    for j in range(pos.shape[0]):
        t = np.nonzero(valid[j] > 0)[0]
        ax.plot(pos[j, t, 0], pos[j, t, 1], "-", color="tab:blue", alpha=0.5, lw=1)
        ax.plot(pos[j, t[:1], 0], pos[j, t[:1], 1], "o", color="tab:blue", ms=3)
    ok, traj, step = _np(pairs.ok) > 0, _np(pairs.traj), _np(pairs.step)
    act, best = _np(pairs.action), _np(pairs.best_action)
    span = float(np.ptp(pos[valid > 0], axis=0).max()) if np.any(valid > 0) else 1.0
    scale = 0.08 * max(span, 1e-6)
    for k in np.nonzero(ok)[0]:
        j, s = int(traj[k]), int(step[k])
        p = pos[j, s]
        ax.plot([p[0]], [p[1]], "o", color="tab:red", ms=6)
        ax.annotate(str(k + 1), p, fontsize=8, color="tab:red", xytext=(3, 3),
                    textcoords="offset points")
        if velocity_actions and act.shape[1] >= 2:
            ax.arrow(p[0], p[1], scale * act[k, 0], scale * act[k, 1], color="tab:red",
                     width=0.003 * span, length_includes_head=True)
            ax.arrow(p[0], p[1], scale * best[k, 0], scale * best[k, 1], color="tab:green",
                     width=0.003 * span, length_includes_head=True)
    title = f"Demonstrations ({what}); red: misleading pairs (rank)"
    if velocity_actions:
        title += "\narrows: agent's a (red) vs best candidate a' (green)"
    ax.set_title(title, fontsize=9)
    ax.set_aspect("equal", adjustable="datalim")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_irl_curve(path: Path, history: list[dict], agent_return: float,
                   pi_hat_return: float | None = None) -> None:
    """pi_hat's stochastic return per ML-IRL iteration (and its deterministic one where the
    iterations evaluated it), the final deterministic pi_hat return, vs the agent's return."""
    plt = _plt()
    if not history:
        return
    it = np.arange(1, len(history) + 1)
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.2))
    ax = axes[0]
    if all("eval_return" in h for h in history):
        ax.plot(it, [h["eval_return"] for h in history], label="pi_hat (deterministic)")
    ax.plot(it, [h["pi_hat_return_stochastic"] for h in history], label="pi_hat (stochastic)",
            alpha=0.7)
    if pi_hat_return is not None:
        ax.plot([it[-1]], [pi_hat_return], "o", color="tab:red",
                label="final pi_hat (deterministic)")
    ax.axhline(agent_return, color="k", ls="--", label="agent pi_A (demonstrations)")
    ax.set_xlabel("ML-IRL iteration")
    ax.set_ylabel("ground-truth return")
    ax.legend(fontsize=8)
    ax = axes[1]
    ax.plot(it, [h["irl_objective"] for h in history], color="tab:purple")
    ax.axhline(0.0, color="k", lw=0.5)
    ax.set_xlabel("ML-IRL iteration")
    ax.set_ylabel("E_D[r_hat] - E_pi_hat[r_hat]")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


_VIEWER_ANCHOR = "var viewer = new Viewer(domElement, system);"


def _viewer_overlay(marks: list[dict], dt: float, length: int, traj: int) -> str:
    rows = json.dumps(marks)
    return f"""
      window.viewer = viewer;
      (function() {{
        const marks = {rows};
        const dt = {dt!r};
        const panel = document.createElement('div');
        panel.style.cssText = 'position:absolute;left:8px;top:8px;background:rgba(255,255,255,0.9);' +
          'font:12px sans-serif;padding:6px 8px;border-radius:4px;max-height:90%;overflow:auto;';
        panel.innerHTML = '<b>Demonstration {traj}</b> ({length} steps)<br>' +
          '<span id="utility-step">step 0</span><br><b>Misleading steps</b> (click to jump):<br>';
        for (const m of marks) {{
          const b = document.createElement('button');
          b.textContent = '#' + m.rank + '  t=' + m.step + '  l=' + m.level.toFixed(3);
          b.style.cssText = 'display:block;margin:2px 0;font:11px monospace;';
          b.onclick = () => {{ viewer.animator.pause(); viewer.animator.seek(m.step * dt); }};
          panel.appendChild(b);
        }}
        document.body.appendChild(panel);
        const label = panel.querySelector('#utility-step');
        function tick() {{
          const a = viewer.animator.action;
          if (a) {{
            const t = Math.round(a.time / dt);
            const hit = marks.find(m => m.step === t);
            label.textContent = 'step ' + t + (hit ? '  <- MISLEADING #' + hit.rank : '');
            label.style.color = hit ? 'red' : 'black';
            label.style.fontWeight = hit ? 'bold' : 'normal';
          }}
          requestAnimationFrame(tick);
        }}
        tick();
      }})();
"""


def write_viewer(path: Path, env, demos, pairs, traj: int | None = None) -> bool:
    """``brax.io.html`` viewer of one demonstration with its misleading steps listed; returns
    False (writing nothing) when the task has no Brax system (e.g. the probes)."""
    raw = getattr(env, "raw_env", env)
    sys = getattr(raw, "sys", None)
    ps = getattr(demos.states, "pipeline_state", None)
    if sys is None or ps is None or not hasattr(ps, "x"):
        return False
    import jax
    from brax.io import html

    ok, trajs = _np(pairs.ok) > 0, _np(pairs.traj)
    if traj is None:
        traj = int(trajs[0]) if ok.any() else 0
    valid = _np(demos.valid)[traj]
    T = int(valid.sum())
    dt = float(getattr(raw, "dt", sys.opt.timestep))
    sys_v = sys.tree_replace({"opt.timestep": dt}) if hasattr(sys, "tree_replace") else sys
    one = jax.device_get(jax.tree_util.tree_map(lambda x: x[traj], ps))  # one transfer, then numpy
    seq = [jax.tree_util.tree_map(lambda x, t=t: x[t], one) for t in range(T)]
    page = html.render(sys_v, seq, height="100vh", colab=False)
    marks = [{"rank": int(k + 1), "step": int(_np(pairs.step)[k]), "level": float(_np(pairs.level)[k])}
             for k in np.nonzero(ok & (trajs == traj))[0]]
    overlay = _viewer_overlay(marks, dt, T, traj)
    if _VIEWER_ANCHOR in page:
        page = page.replace(_VIEWER_ANCHOR, _VIEWER_ANCHOR + overlay)
    else:  # the viewer template changed: still list the steps statically
        items = "".join(f"<li>#{m['rank']} t={m['step']} l={m['level']:.3f}</li>" for m in marks)
        page = page.replace("<body>", f"<body><ul>{items}</ul>", 1)
    Path(path).write_text(page)
    return True
