"""Helpers shared by the probes that reopen a finished `python -m utility_jax.run` directory."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def load_seed_explanation(run_dir: Path, seed_index: int = 0):
    """(saved config.json, env, seed, Explanation of that seed) of a finished run directory, or
    of a bundle (``utility_jax.portable``: a ``.tgz`` file, unpacked into a temporary folder;
    its explanations carry no Q_omega, which is NaN)."""
    import shutil
    import tempfile

    from utility_jax.envs import make_env
    from utility_jax.explain import explain_preset, load_explanation

    if Path(run_dir).is_file():
        from utility_jax.portable import import_bundle, read_bundle

        tmp = Path(tempfile.mkdtemp(prefix="bundle_"))
        try:
            import_bundle(Path(run_dir), tmp, read_bundle(Path(run_dir))["config"])
            return load_seed_explanation(tmp, seed_index)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    saved = json.loads((Path(run_dir) / "config.json").read_text())
    env = make_env(saved["task"], delay=saved["delay"], episode_length=saved["episode_length"])
    seed = saved.get("seed", 0) + seed_index
    ex = load_explanation(Path(run_dir) / "explain" / f"seed{seed}", env,
                          explain_preset(saved["preset"]))
    return saved, env, seed, ex


def deterministic_agent(run_dir: Path, env):
    """The run's SAC agent (seed 0's actor) as a deterministic black-box ``policy(obs, key)``."""
    from utility_jax.agents.sac import policy_mode

    spec = importlib.util.spec_from_file_location(
        "explain_throughput", ROOT / "benchmarks" / "explain_throughput.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    sac, actor = bench.load_agent_run(Path(run_dir), env)
    return lambda obs, key: policy_mode(sac.nets, actor, obs)
