"""Plot the SAC decay probe: deterministic return and control cost over env steps, ours vs Brax.

Reads the JSON files written by `experiments/sac_decay_probe.py` and
`experiments/brax_sac_reference.py` from one folder and writes `decay.png` there.

    python experiments/plot_sac_decay.py results/cpu/sac_decay
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def probe_curves(path: Path) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """variant -> (env steps, seed-mean deterministic return, seed-mean control reward)."""
    r = json.loads(path.read_text())
    steps = np.array([c["env_steps"] for c in r["chunks"]])
    out = {}
    for i, v in enumerate(r["variants"]):
        ret = np.array([np.mean(c["det_return"][i]) for c in r["chunks"]])
        ctrl = np.array([np.mean(c["det_ctrl"][i]) for c in r["chunks"]])
        out[v] = (steps, ret, ctrl)
    return out


def brax_curve(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(env steps, seed-mean return, seed-mean control reward) of Brax's SAC."""
    r = json.loads(path.read_text())
    seeds = list(r["seeds"].values())
    n = min(len(s) for s in seeds)
    steps = np.array([p["env_steps"] for p in seeds[0][:n]])
    ret = np.mean([[p["eval_return"] for p in s[:n]] for s in seeds], axis=0)
    ctrl = np.mean([[p["eval_ctrl"] for p in s[:n]] for s in seeds], axis=0)
    return steps, ret, ctrl


def main() -> None:
    """Draw the two panels from the files found in the folder given on the command line."""
    folder = Path(sys.argv[1])
    fig, (ax_r, ax_c) = plt.subplots(1, 2, figsize=(12, 4.5))
    lines = []
    if (folder / "delayed_long.json").exists():
        for v, c in probe_curves(folder / "delayed_long.json").items():
            lines.append((f"ours, delayed, {v}", c, "-"))
    if (folder / "dense.json").exists():
        c = probe_curves(folder / "dense.json")["learned_alpha"]
        lines.append(("ours, dense, learned_alpha", c, "--"))
    if (folder / "brax_dense.json").exists():
        lines.append(("Brax 0.14.2 SAC, dense", brax_curve(folder / "brax_dense.json"), ":"))
    if (folder / "brax_dense_normobs.json").exists():
        lines.append(("Brax 0.14.2 SAC, dense, normalised obs",
                      brax_curve(folder / "brax_dense_normobs.json"), "-."))
    for label, (steps, ret, ctrl), style in lines:
        ax_r.plot(steps, ret, style, label=label)
        ax_c.plot(steps, ctrl, style, label=label)
    ax_r.axhline(100, color="grey", lw=0.5)
    ax_r.set(xlabel="env steps", ylabel="deterministic return (T = 100)",
             title="ant, cpu agent preset: return")
    ax_c.set(xlabel="env steps", ylabel="control reward  -0.5 sum |a|^2 (per episode)",
             title="the part that falls: control cost")
    ax_r.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(folder / "decay.png", dpi=110)
    print(f"wrote {folder / 'decay.png'}")


if __name__ == "__main__":
    main()
