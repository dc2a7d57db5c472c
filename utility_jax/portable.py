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
explanation's Q_omega is NaN, so that a use of it cannot pass unseen. From session 55 on a bundle
also carries the agent's final actors (``ACTORS``, the policy the explanation treats as a black
box): a run from it given other ML-IRL options (``--irl-objective``, ``--irl-iterations``,
``--demo-policy``) explains the agent again with them, with the same demonstration keys as the
bundle's run, instead of importing the explanations; the agent stage is still not run.

An *agent-only* bundle (``export --agent-only``) carries the agent's records and actors but no
explanations: what a cell cut after its agent stage (a device call's timeout) leaves, so that a
call on another machine continues it from the explanation stage instead of training the agent
again. A run from it always explains the agent, with the run's ML-IRL options.

    python -m utility_jax.portable export RUN_DIR BUNDLE.tgz [--records RESULTS_DIR] [--agent-only]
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
ACTORS = "agent/actors.npz"
"""The agent's final actor parameters, every seed's stacked (from session 55's export on; a run
from a bundle keeps them at the same path): what its black-box policy needs, so that a run
from the bundle can explain the agent again with other ML-IRL options (``--irl-objective``,
``--irl-iterations``, ``--demo-policy``) without training it. About 0.3 MB per seed for the
MJX tasks' 256 x 256 actors."""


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


def _npz(leaves: list) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **{f"leaf_{i:04d}": np.asarray(x) for i, x in enumerate(leaves)})
    return buf.getvalue()


def _leaves_fitting(raw: bytes, template: Any, what: str) -> Any:
    """The pytree of ``template``'s structure from the npz bytes ``raw``; BundleError (``what``
    names the part) when the arrays' number, shapes or dtypes differ from the template's."""
    import jax
    import jax.numpy as jnp

    with np.load(io.BytesIO(raw), allow_pickle=False) as z:
        got = [z[k] for k in sorted(z.files)]
    want, treedef = jax.tree_util.tree_flatten(template)
    if len(got) != len(want) or any(g.shape != w.shape or g.dtype != w.dtype
                                    for g, w in zip(got, want, strict=False)):
        raise BundleError(f"{what} does not fit this code's networks (its shapes differ): "
                          "export the bundle again with this code")
    return jax.tree_util.tree_unflatten(treedef, [jnp.asarray(g) for g in got])


def _agent_of(cfg: dict, env) -> Any:
    from utility_jax.agents.algos import make_agent, saved_agent_config

    algo = cfg.get("agent_algo", "sac")
    return make_agent(algo, env, saved_agent_config(algo, cfg))


def final_actors(run_dir: Path, cfg: dict, env) -> Any:
    """The stacked actor parameters of the finished agent of run ``run_dir`` (config ``cfg``),
    from its last checkpoint, or for a run from a bundle those it keeps at ``ACTORS``; None when
    it has neither (its checkpoints deleted, or its bundle carried none)."""
    import jax

    from utility_jax.agents.algos import actor_params, sweep_init_args
    from utility_jax.checkpoint import latest_checkpoint, read_meta, restore_checkpoint
    from utility_jax.sharding import placed_like

    agent = _agent_of(cfg, env)
    seed, seeds = int(cfg.get("seed", 0)), int(cfg["seeds"])
    latest = latest_checkpoint(Path(run_dir) / "agent" / "checkpoints")
    if latest is None or int(read_meta(latest)["chunks_done"]) != agent.cfg.num_chunks:
        return load_actors(run_dir, agent, seed, seeds)
    # Placed on the default device, so that a checkpoint saved on several reads here too.
    shapes = jax.eval_shape(jax.vmap(agent.init), *sweep_init_args(agent, seed, seeds))
    ts = restore_checkpoint(latest, placed_like(shapes, None))
    return jax.vmap(lambda t: actor_params(agent, t))(ts)


def load_actors(run_dir: Path, agent: Any, seed: int, seeds: int) -> Any:
    """The stacked actors of ``agent`` (seeds ``seed`` .. ``seed + seeds - 1``) that a run from
    a bundle keeps at ``run_dir / ACTORS``, or None when it has none (its bundle was exported
    before session 55). BundleError when they do not fit ``agent``'s networks."""
    from utility_jax.agents.algos import stacked_actor_template

    path = Path(run_dir) / ACTORS
    if not path.is_file():
        return None
    return _leaves_fitting(path.read_bytes(), stacked_actor_template(agent, seed, seeds),
                           f"the agent's actors in {path}")


def bundle_actors(path: Path) -> tuple[Any, Any, Any, dict]:
    """(env, agent, stacked actors, the bundle's run config) of the bundle at ``path``: its
    run's task and the agent's final actors (seeds ``config["seed"]`` on), for a probe that
    demonstrates the agent without a run directory. BundleError when it is not a bundle or
    carries no actors (exported before session 55), or they do not fit this code's networks."""
    meta = read_bundle(path)
    cfg = meta["config"]
    if not meta.get("agent_actors"):
        raise BundleError(f"{path} carries no agent actors (exported before session 55): export "
                          "its run again with this code")
    from utility_jax.agents.algos import stacked_actor_template
    from utility_jax.envs import make_env

    env = make_env(cfg["task"], delay=cfg["delay"], episode_length=cfg["episode_length"])
    agent = _agent_of(cfg, env)
    with tarfile.open(path, "r:gz") as tar:
        raw = tar.extractfile(ACTORS).read()
    seed, seeds = int(cfg.get("seed", 0)), int(cfg["seeds"])
    actors = _leaves_fitting(raw, stacked_actor_template(agent, seed, seeds),
                             f"the agent's actors in {path}")
    return env, agent, actors, cfg


def export_bundle(run_dir: Path, dest: Path, records_dir: Path | None = None,
                  agent_only: bool = False) -> Path:
    """Write the bundle of the explained run ``run_dir`` to ``dest`` (a .tgz, written whole:
    to a temporary file, then renamed) and return ``dest``. With ``agent_only`` the bundle
    leaves the explanations out (bundle.json's ``explained`` is False) and must carry the
    agent's actors: a run from it explains the agent again.

    Raises RunDirError when ``run_dir`` is not a run directory, its agent stage is not finished,
    a seed's explanation is missing, or (``agent_only``) the agent's final actors cannot be had
    (each message says what to run first)."""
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
                            "explanation_metrics": {}, "records": [],
                            "explained": not agent_only}
    with tarfile.open(tmp, "w:gz") as tar:
        for f in AGENT_FILES:
            tar.add(run_dir / "agent" / f, arcname=f"agent/{f}")
        for seed, d in () if agent_only else _seed_dirs(run_dir, cfg):
            try:
                ex = load_explanation(d, env, ecfg)
            except CheckpointError as e:
                tmp.unlink(missing_ok=True)
                raise RunDirError(f"seed {seed} of {run_dir} has no saved explanation ({e}): "
                                  "run a UTILITY method in it first (`python -m utility_jax.run "
                                  f"--resume {run_dir} --methods constraint-only`)") from e
            _add_bytes(tar, f"explain/seed{seed}/carried.npz",
                       _npz(jax.tree_util.tree_leaves(_carried(ex))))
            tar.add(d / "explanation.json", arcname=f"explain/seed{seed}/explanation.json")
            meta["explanation_metrics"][str(seed)] = ex.metrics
        why = "it keeps no final agent checkpoint (nor actors from a bundle)"
        try:
            actors = final_actors(run_dir, cfg, env)
        except Exception as e:  # noqa: BLE001 - an extra: the bundle is of use without it
            actors = None
            why = f"its agent's final actors cannot be read ({type(e).__name__}: {e})"
            if not agent_only:
                print(f"[portable] the agent's actors are left out of {dest} ({why}): runs from "
                      "it cannot explain the agent again", file=sys.stderr)
        if actors is None and agent_only:
            tmp.unlink(missing_ok=True)
            raise RunDirError(f"{run_dir}: {why}, and an agent-only bundle is nothing without "
                              "the actors")
        if actors is not None:
            _add_bytes(tar, ACTORS, _npz(jax.tree_util.tree_leaves(actors)))
        meta["agent_actors"] = actors is not None
        if records_dir is not None and run_id is not None:
            meta["records"] = run_records(records_dir, run_id)
        _add_bytes(tar, "bundle.json", json.dumps(meta, indent=1).encode())
    tmp.replace(dest)
    return dest


def explained(meta: dict) -> bool:
    """Whether the bundle whose bundle.json is ``meta`` carries its run's explanations (every
    bundle but an agent-only one)."""
    return bool(meta.get("explained", True))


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


def import_bundle(path: Path, run_dir: Path, config: dict, explanations: bool = True) -> dict:
    """Unpack the bundle at ``path`` into the new run directory ``run_dir``: each seed's
    explanation under explain/seed<i>/ (its carried arrays restored into the explanation's full
    layout, Q_omega NaN, so that ``load_explanation`` reads it; skipped with ``explanations``
    False, for a run that explains the agent again), the agent's actors at ``ACTORS`` when the
    bundle has them, then ``config`` as config.json, then the agent's records under agent/
    (evaluation.json last: it marks the agent stage done, and every other file is in place by
    then). Returns the bundle's bundle.json.

    Raises BundleError when the bundle is unreadable, its arrays do not fit its own config
    (exported by code with other network sizes), ``explanations`` is False and it has no
    actors, or ``explanations`` is True and it is an agent-only bundle."""
    import dataclasses

    import jax.numpy as jnp
    from jax import tree_util

    from utility_jax.envs import make_env
    from utility_jax.explain import explain_preset
    from utility_jax.explain.stage import explanation_template, save_explanation, saved_q_ensemble

    meta = read_bundle(path)
    cfg = meta["config"]
    run_dir = Path(run_dir)
    if explanations and not explained(meta):
        raise BundleError(f"{path} is an agent-only bundle (no explanations): a run from it "
                          "explains the agent (`python -m utility_jax.run --from-bundle`), and "
                          "a probe needs the bundle of an explained run")
    if not explanations and not meta.get("agent_actors"):
        raise BundleError(f"{path} has no agent actors (exported before session 55), so its "
                          "agent cannot be explained again: export the run again")
    env = make_env(cfg["task"], delay=cfg["delay"], episode_length=cfg["episode_length"])
    ecfg = explain_preset(cfg["preset"])
    try:
        with tarfile.open(path, "r:gz") as tar:
            for seed, d in _seed_dirs(run_dir, cfg) if explanations else ():
                d.mkdir(parents=True, exist_ok=True)
                (d / "explanation.json").write_bytes(
                    tar.extractfile(f"explain/seed{seed}/explanation.json").read())
                members = saved_q_ensemble(d)
                scfg = ecfg if members in (None, ecfg.mc.q_ensemble) else dataclasses.replace(
                    ecfg, mc=dataclasses.replace(ecfg.mc, q_ensemble=members))
                tmpl = explanation_template(env, scfg)
                parts = _leaves_fitting(
                    tar.extractfile(f"explain/seed{seed}/carried.npz").read(), _carried(tmpl),
                    f"seed {seed}'s explanation in {path} ({cfg['task']}, {cfg['preset']} "
                    "preset)")
                nan_q = tree_util.tree_map(lambda s: jnp.full(s.shape, jnp.nan, s.dtype),
                                           tmpl.q_params)
                save_explanation(d, tmpl.replace(**parts, q_params=nan_q,
                                                 metrics=meta["explanation_metrics"][str(seed)]))
            (run_dir / "agent").mkdir(parents=True, exist_ok=True)
            if meta.get("agent_actors"):
                (run_dir / ACTORS).write_bytes(tar.extractfile(ACTORS).read())
                # They fit this code's agent (BundleError if not).
                load_actors(run_dir, _agent_of(cfg, env), int(cfg.get("seed", 0)),
                            int(cfg["seeds"]))
            (run_dir / "config.json").write_text(json.dumps(config, indent=1))
            for f in AGENT_FILES:
                (run_dir / "agent" / f).write_bytes(tar.extractfile(f"agent/{f}").read())
    except BundleError:
        raise
    except (KeyError, OSError, ValueError, AttributeError, tarfile.TarError, EOFError) as e:
        raise BundleError(f"{path} could not be unpacked ({type(e).__name__}: {e}): it is "
                          "corrupt or cut short; export it again from its run directory") from e
    return meta


def main(argv: list[str] | None = None) -> None:
    """``export RUN_DIR BUNDLE [--records DIR] [--agent-only]`` or ``show BUNDLE``."""
    import argparse

    p = argparse.ArgumentParser(prog="python -m utility_jax.portable", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="verb", required=True)
    e = sub.add_parser("export", help="write the bundle of an explained run directory")
    e.add_argument("run_dir", type=Path, help="a run directory whose explanation is done")
    e.add_argument("bundle", type=Path, help="the bundle to write (.tgz)")
    e.add_argument("--records", type=Path, default=None,
                   help="folder of paper_tables results files: the run's records go along")
    e.add_argument("--agent-only", action="store_true",
                   help="leave the explanations out (a run whose agent stage alone is done): a "
                        "run from the bundle explains the agent")
    s = sub.add_parser("show", help="print what a bundle holds")
    s.add_argument("bundle", type=Path)
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    try:
        if args.verb == "export":
            out = export_bundle(args.run_dir, args.bundle, args.records, args.agent_only)
            meta = read_bundle(out)
            print(f"[portable] wrote {out} ({out.stat().st_size / 1e6:.2f} MB): "
                  f"{'agent only, ' if args.agent_only else ''}"
                  f"{meta['config']['task']}, {meta['config']['seeds']} seed(s), "
                  f"{len(meta['records'])} record(s) of run {meta['paper_run_id']}"
                  + ("" if meta["agent_actors"] else "; no agent actors (no final checkpoint)"))
        else:
            meta = read_bundle(args.bundle)
            c = meta["config"]
            print(json.dumps({k: meta[k] for k in ("source", "paper_run_id", "created")}
                             | {"task": c["task"], "delay": c["delay"],
                                "episode_length": c["episode_length"], "preset": c["preset"],
                                "seeds": c["seeds"], "seed": c.get("seed", 0),
                                "agent_algo": c.get("agent_algo", "sac"),
                                "agent_actors": bool(meta.get("agent_actors")),
                                "explained": explained(meta),
                                "records": [sorted(r["methods"]) for r in meta["records"]]},
                             indent=1))
    except (BundleError, RunDirError) as err:
        raise SystemExit(f"[portable] {err}") from None


if __name__ == "__main__":
    main()
