"""Bundles of an explained run: what UTILITY's variants need, small enough to carry elsewhere.

A run directory holds the agent's whole state (networks, optimisers, a replay buffer of up to 1M
transitions per seed) and each seed's explanation (with Q_omega, a 5-member ensemble). UTILITY
and its ablations start from pi_hat and use only the explanation's pi_hat, r_hat (with its
rescaling) and cost c (paper Algorithm 1; the agent is a black box seen through its
demonstrations), so a bundle carries those, the agent's records (metrics.jsonl, evaluation.json)
and the run's config, about 0.3 MB per seed for the MJX tasks. ``python -m utility_jax.run
--from-bundle FILE`` starts a new run from one without the agent's state: the agent and
explanation stages are not run, and only the methods that start from pi_hat can be (utility,
shaping-only, constraint-only, shaping-no-diff). Q_omega is not carried: it is needed only inside
the explanation stage (for the misleading levels, already in the bundle), and an imported
explanation's Q_omega is NaN, so that a use of it cannot pass unseen.

    python -m utility_jax.portable export RUN_DIR BUNDLE.tgz [--records RESULTS_DIR]
    python -m utility_jax.portable show BUNDLE.tgz

``--records``: a folder of ``experiments/paper_tables.py`` results files; the records of the run
(its ``paper_run_id``) go into the bundle, so that a probe run from it can be compared with the
same agent's SAC continued (``paper_tables.py --from-bundle``).
"""

from __future__ import annotations

import io
import json
import sys
import tarfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from utility_jax.errors import RunDirError

FORMAT = "utility_jax explained-run bundle"
"""The ``format`` field of a bundle's bundle.json."""
VERSION = 1
"""The bundle layout this code writes and reads."""
FROM_PI_HAT = ("utility", "shaping-only", "constraint-only", "shaping-no-diff")
"""The methods a run from a bundle can run: those that need only the explanation (RICE+constraint
builds its cost from the agent's critic, and the others continue the agent's state)."""
AGENT_FILES = ("metrics.jsonl", "evaluation.json")
"""The agent's records that a bundle carries (agent/...)."""


class BundleError(ValueError):
    """A bundle that is missing, unreadable, of another layout, or does not fit the run that
    would use it (the message says what to do)."""


def _carried(ex) -> dict:
    """The parts of an Explanation a bundle carries (all but Q_omega)."""
    return {"reward_params": ex.reward_params, "reward_scale": ex.reward_scale,
            "actor_params": ex.actor_params, "pairs": ex.pairs, "cost_params": ex.cost_params,
            "level": ex.level}


def _seed_dirs(run_dir: Path, cfg: dict) -> list[tuple[int, Path]]:
    first = int(cfg.get("seed", 0))
    return [(first + i, run_dir / "explain" / f"seed{first + i}") for i in range(cfg["seeds"])]


def run_records(records_dir: Path, run_id: str) -> list[dict]:
    """The records of run ``run_id`` in the paper_tables results files of ``records_dir``."""
    out = []
    for f in sorted(Path(records_dir).glob("*.json")):
        try:
            d = json.loads(f.read_text())
        except (OSError, ValueError):
            continue
        if isinstance(d, dict) and "runs" in d:
            out += [r for r in d["runs"] if r.get("run") == run_id]
    return out


def _add_bytes(tar: tarfile.TarFile, name: str, data: bytes) -> None:
    info = tarfile.TarInfo(name)
    info.size, info.mtime, info.mode = len(data), int(time.time()), 0o644
    tar.addfile(info, io.BytesIO(data))


def export_bundle(run_dir: Path, dest: Path, records_dir: Path | None = None) -> Path:
    """Write the bundle of the explained run ``run_dir`` to ``dest`` (a .tgz, written whole:
    to a temporary file, then renamed) and return ``dest``.

    Raises RunDirError when ``run_dir`` is not a run directory, its agent stage is not finished,
    or a seed's explanation is missing (each message says what to run first)."""
    import jax

    from utility_jax.envs import make_env
    from utility_jax.errors import CheckpointError
    from utility_jax.explain import explain_preset, load_explanation

    run_dir, dest = Path(run_dir), Path(dest)
    try:
        cfg = json.loads((run_dir / "config.json").read_text())
    except (OSError, ValueError) as e:
        raise RunDirError(f"{run_dir} is not a run directory (no readable config.json): pass a "
                          "folder that `python -m utility_jax.run` created") from e
    for f in AGENT_FILES:
        if not (run_dir / "agent" / f).is_file():
            raise RunDirError(f"{run_dir}/agent/{f} is missing: the agent stage has not finished; "
                              f"finish it with `python -m utility_jax.run --resume {run_dir}`")
    env = make_env(cfg["task"], delay=cfg["delay"], episode_length=cfg["episode_length"])
    ecfg = explain_preset(cfg["preset"])
    run_id_file = run_dir / "paper_run_id"
    run_id = run_id_file.read_text().strip() if run_id_file.is_file() else None
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = dest.with_name(dest.name + ".tmp")
    meta: dict[str, Any] = {"format": FORMAT, "version": VERSION, "source": run_dir.name,
                            "paper_run_id": run_id, "config": cfg,
                            "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                            "explanation_metrics": {}, "records": []}
    with tarfile.open(tmp, "w:gz") as tar:
        for f in AGENT_FILES:
            tar.add(run_dir / "agent" / f, arcname=f"agent/{f}")
        for seed, d in _seed_dirs(run_dir, cfg):
            try:
                ex = load_explanation(d, env, ecfg)
            except CheckpointError as e:
                tmp.unlink(missing_ok=True)
                raise RunDirError(f"seed {seed} of {run_dir} has no saved explanation ({e}): "
                                  "run a UTILITY method in it first (`python -m utility_jax.run "
                                  f"--resume {run_dir} --methods constraint-only`)") from e
            leaves = jax.tree_util.tree_leaves(_carried(ex))
            buf = io.BytesIO()
            np.savez(buf, **{f"leaf_{i:04d}": np.asarray(x) for i, x in enumerate(leaves)})
            _add_bytes(tar, f"explain/seed{seed}/carried.npz", buf.getvalue())
            tar.add(d / "explanation.json", arcname=f"explain/seed{seed}/explanation.json")
            meta["explanation_metrics"][str(seed)] = ex.metrics
        if records_dir is not None and run_id is not None:
            meta["records"] = run_records(records_dir, run_id)
        _add_bytes(tar, "bundle.json", json.dumps(meta, indent=1).encode())
    tmp.replace(dest)
    return dest


def read_bundle(path: Path) -> dict:
    """The bundle.json of the bundle at ``path`` (BundleError when it is missing, not a bundle,
    or of another layout)."""
    path = Path(path)
    if not path.is_file():
        raise BundleError(f"no bundle at {path}: write one with `python -m utility_jax.portable "
                          "export RUN_DIR BUNDLE.tgz`")
    try:
        with tarfile.open(path, "r:gz") as tar:
            meta = json.loads(tar.extractfile("bundle.json").read())
    except (OSError, KeyError, ValueError, AttributeError, tarfile.TarError, EOFError) as e:
        raise BundleError(f"{path} is not a readable bundle ({type(e).__name__}: {e}): it is "
                          "corrupt or cut short; export it again from its run directory") from e
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise BundleError(f"{path} is not a {FORMAT} (its bundle.json says otherwise)")
    if meta.get("version") != VERSION:
        raise BundleError(f"{path} is a bundle of layout {meta.get('version')}, this code reads "
                          f"layout {VERSION}: export it again with this code")
    return meta


def import_bundle(path: Path, run_dir: Path, config: dict) -> dict:
    """Unpack the bundle at ``path`` into the new run directory ``run_dir``: each seed's
    explanation under explain/seed<i>/ (its carried arrays restored into the explanation's full
    layout, Q_omega NaN, so that ``load_explanation`` reads it), then ``config`` as config.json,
    then the agent's records under agent/ (evaluation.json last: it marks the agent stage done,
    and every other file is in place by then). Returns the bundle's bundle.json.

    Raises BundleError when the bundle is unreadable or its arrays do not fit its own config
    (exported by code with other network sizes)."""
    import dataclasses

    import jax
    import jax.numpy as jnp

    from utility_jax.envs import make_env
    from utility_jax.explain import explain_preset
    from utility_jax.explain.stage import explanation_template, save_explanation, saved_q_ensemble

    meta = read_bundle(path)
    cfg = meta["config"]
    run_dir = Path(run_dir)
    env = make_env(cfg["task"], delay=cfg["delay"], episode_length=cfg["episode_length"])
    ecfg = explain_preset(cfg["preset"])
    try:
        with tarfile.open(path, "r:gz") as tar:
            for seed, d in _seed_dirs(run_dir, cfg):
                d.mkdir(parents=True, exist_ok=True)
                (d / "explanation.json").write_bytes(
                    tar.extractfile(f"explain/seed{seed}/explanation.json").read())
                members = saved_q_ensemble(d)
                scfg = ecfg if members in (None, ecfg.mc.q_ensemble) else dataclasses.replace(
                    ecfg, mc=dataclasses.replace(ecfg.mc, q_ensemble=members))
                tmpl = explanation_template(env, scfg)
                raw = tar.extractfile(f"explain/seed{seed}/carried.npz").read()
                with np.load(io.BytesIO(raw), allow_pickle=False) as z:
                    got = [z[k] for k in sorted(z.files)]
                want, treedef = jax.tree_util.tree_flatten(_carried(tmpl))
                if len(got) != len(want) or any(g.shape != w.shape or g.dtype != w.dtype
                                                for g, w in zip(got, want, strict=False)):
                    raise BundleError(
                        f"seed {seed}'s explanation in {path} does not fit the {cfg['task']} "
                        f"{cfg['preset']} preset of this code (its shapes differ): export the "
                        "bundle again with this code")
                parts = jax.tree_util.tree_unflatten(treedef, [jnp.asarray(g) for g in got])
                nan_q = jax.tree_util.tree_map(lambda s: jnp.full(s.shape, jnp.nan, s.dtype),
                                               tmpl.q_params)
                save_explanation(d, tmpl.replace(**parts, q_params=nan_q,
                                                 metrics=meta["explanation_metrics"][str(seed)]))
            (run_dir / "config.json").write_text(json.dumps(config, indent=1))
            (run_dir / "agent").mkdir(parents=True, exist_ok=True)
            for f in AGENT_FILES:
                (run_dir / "agent" / f).write_bytes(tar.extractfile(f"agent/{f}").read())
    except BundleError:
        raise
    except (KeyError, OSError, ValueError, AttributeError, tarfile.TarError, EOFError) as e:
        raise BundleError(f"{path} could not be unpacked ({type(e).__name__}: {e}): it is "
                          "corrupt or cut short; export it again from its run directory") from e
    return meta


def main(argv: list[str] | None = None) -> None:
    """``export RUN_DIR BUNDLE [--records DIR]`` or ``show BUNDLE``."""
    import argparse

    p = argparse.ArgumentParser(prog="python -m utility_jax.portable", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="verb", required=True)
    e = sub.add_parser("export", help="write the bundle of an explained run directory")
    e.add_argument("run_dir", type=Path, help="a run directory whose explanation is done")
    e.add_argument("bundle", type=Path, help="the bundle to write (.tgz)")
    e.add_argument("--records", type=Path, default=None,
                   help="folder of paper_tables results files: the run's records go along")
    s = sub.add_parser("show", help="print what a bundle holds")
    s.add_argument("bundle", type=Path)
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    try:
        if args.verb == "export":
            out = export_bundle(args.run_dir, args.bundle, args.records)
            meta = read_bundle(out)
            print(f"[portable] wrote {out} ({out.stat().st_size / 1e6:.2f} MB): "
                  f"{meta['config']['task']}, {meta['config']['seeds']} seed(s), "
                  f"{len(meta['records'])} record(s) of run {meta['paper_run_id']}")
        else:
            meta = read_bundle(args.bundle)
            c = meta["config"]
            print(json.dumps({k: meta[k] for k in ("source", "paper_run_id", "created")}
                             | {"task": c["task"], "delay": c["delay"],
                                "episode_length": c["episode_length"], "preset": c["preset"],
                                "seeds": c["seeds"], "seed": c.get("seed", 0),
                                "agent_algo": c.get("agent_algo", "sac"),
                                "records": [sorted(r["methods"]) for r in meta["records"]]},
                             indent=1))
    except (BundleError, RunDirError) as err:
        raise SystemExit(f"[portable] {err}") from None


if __name__ == "__main__":
    main()
