"""The explanation stage: demonstrations -> ML-IRL -> Monte-Carlo Q -> misleading pairs -> cost -> report.

``run_explanation(env, policy, cfg, out_dir, key) -> Explanation`` is what the CLI's ``explain``
stage calls; ``run_explanation_batched(env, policy_fn, actors, cfg, out_dirs, keys)`` explains S
agents (actors stacked on a seed axis) at once, every program vmapped over the seeds. Each numerical
step is one jitted program (compiled once); the only Python loop is the host loop over ML-IRL
iterations (one jitted iteration each, with the state donated), which prints progress and writes
``irl_metrics.jsonl``. After an iteration that ends ``ExplainConfig.irl_checkpoint_s`` seconds or
more after the last save, and after the last one, ML-IRL's state is saved under the first seed's
folder (``irl_progress/``) with the demonstrations it learns from, so that a stage cut short (a
device call's time limit) goes on from there, on those demonstrations, when it is run again with
the same configuration, keys and agents, with the same result (tested); the folder is removed
once the explanation is saved. Wall times of the parts (compile included; for all seeds of a
batch) are recorded in ``metrics["time_*"]``, with ``metrics["batched_seeds"]`` the number of
seeds."""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import shutil
import time
from pathlib import Path
from typing import Any, Callable, NamedTuple

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from utility_jax.agents.sac import SACNets
from utility_jax.aot import MEMORY_CHECK_MIN_BYTES, AheadOfTime, Program
from utility_jax.explain import report
from utility_jax.explain.cost import CostConfig, CostHParams, CostParams, cost_return, make_cost
from utility_jax.explain.demos import (
    Demos,
    Policy,
    PolicyFn,
    collect_demos,
    flatten_pairs,
    mode_and_sample_episodes,
    take_trajectories,
)
from utility_jax.explain.irl import (
    MLIRL,
    IRLConfig,
    IRLHParams,
    RewardNet,
    RewardParams,
    RewardScale,
    apply_reward,
)
from utility_jax.explain.mc_q import (
    MCQConfig,
    MCQHParams,
    QParams,
    build_regression_set,
    fidelity_check,
    fit_q,
    q_features,
    q_net_of,
)
from utility_jax.explain.misleading import (
    MisleadingConfig,
    MisleadingHParams,
    MisleadingPairs,
    misleading_level,
    top_k_pairs,
)


@dataclasses.dataclass(frozen=True)
class ExplainConfig:
    """Static configuration of the whole explanation stage."""

    num_demos: int = 10
    """m, demonstrated trajectories (one episode of ``env.episode_length`` steps each)."""
    irl: IRLConfig = IRLConfig()
    """ML-IRL (high-level explanation)."""
    mc: MCQConfig = MCQConfig()
    """Monte-Carlo Q of pi_hat and its regression."""
    misleading: MisleadingConfig = MisleadingConfig()
    """Misleading level and the top-K set C."""
    cost: CostConfig = CostConfig()
    """Cost on C."""
    fidelity_rollouts: int = 0
    """If > 0: Monte-Carlo check of every pair of C (return of a' vs a, this many rollouts each,
    paired), reported as ``fidelity_*`` metrics and per pair in explanation.json."""
    viewer: bool = True
    """Write ``demo_viewer.html`` (Brax/MJX tasks only)."""
    compile_workers: int | None = None
    """Threads that compile the stage's programs ahead of time, overlapping their XLA compiles
    (``utility_jax.aot``): None = one per CPU core (at most 8); 0 = each program compiled in
    the main thread before the next is traced. The results do not depend on it."""
    progress: bool = True
    """Print one line per 10% of the ML-IRL iterations."""
    irl_checkpoint_s: float | None = 60.0
    """Save ML-IRL's state (all seeds of the batch: networks, optimisers, the inner SAC's replay
    buffer; 188 MB for 5 walker2d seeds at the gpu preset) after the first iteration that ends
    this many seconds or more after ML-IRL began or was last saved, under ``irl_progress/`` of
    the first seed's folder, so that an interrupted stage resumes ML-IRL there; 0: after every
    iteration, None: never. By time, not by iterations, so that a short ML-IRL (8 s for 5 ant
    seeds on an H200) is not slowed by saves (1.5-2 s each for 196 MB on the dev CPU). The
    results do not depend on it."""

    def validate(self) -> "ExplainConfig":
        """Raise ValueError for an impossible configuration."""
        if self.num_demos < 1:
            raise ValueError(f"num_demos must be >= 1, got {self.num_demos}")
        if self.irl_checkpoint_s is not None and not self.irl_checkpoint_s >= 0:
            raise ValueError(f"irl_checkpoint_s must be >= 0 or None, got "
                             f"{self.irl_checkpoint_s}")
        self.irl.validate()
        self.mc.validate()
        self.misleading.validate()
        return self


class ExplainHParams(NamedTuple):
    """Sweepable scalars of the explanation stage."""

    irl: IRLHParams = IRLHParams()
    mc: MCQHParams = MCQHParams()
    misleading: MisleadingHParams = MisleadingHParams()
    cost: CostHParams = CostHParams()


@flax.struct.dataclass
class Explanation:
    """The two-level explanation of an agent (a pytree; the modules and metrics are static)."""

    reward_params: RewardParams
    """r_hat (high-level explanation)."""
    reward_scale: RewardScale
    """Affine map of r_hat onto r's scale."""
    actor_params: Any
    """pi_hat, the soft policy of r_hat (SAC actor parameters)."""
    q_params: QParams
    """Q_omega, the regression of Q^{pi_hat}_r."""
    pairs: MisleadingPairs
    """C, the top-K misleading pairs of D (low-level explanation)."""
    cost_params: CostParams
    """The cost c(s, a) on C."""
    level: jax.Array
    """[m, T] misleading level of every demonstrated pair (0 on invalid steps)."""
    reward_net: RewardNet = flax.struct.field(pytree_node=False)
    sac_nets: SACNets = flax.struct.field(pytree_node=False)
    q_net: Any = flax.struct.field(pytree_node=False)
    metrics: dict = flax.struct.field(pytree_node=False, default_factory=dict)
    """Scalar metrics (python floats): imitation quality, R^2, l statistics, J_c, timings."""

    def r_hat(self, obs, action) -> jax.Array:
        """r_hat(s, a) (raw scale)."""
        return apply_reward(self.reward_net, self.reward_params, obs, action)

    def r_hat_scaled(self, obs, action) -> jax.Array:
        """r_hat(s, a) on r's scale."""
        return self.reward_scale.scale * self.r_hat(obs, action) + self.reward_scale.shift

    def q(self, obs, action, feat) -> jax.Array:
        """Q_omega(s, a, f) with f the state features of ``mc_q.q_features``."""
        return self.q_net.apply(self.q_params, obs, action, feat)

    def pi_hat(self, deterministic: bool = False) -> Policy:
        """pi_hat as a black-box ``policy(obs, key)``."""
        from utility_jax.agents.sac import policy_mode, policy_sample

        if deterministic:
            return lambda obs, key: policy_mode(self.sac_nets, self.actor_params, obs)
        return lambda obs, key: policy_sample(self.sac_nets, self.actor_params, obs, key)[0]


STATE_DIR = "explanation_state"
"""Sub-folder of the stage's output directory holding the Explanation's arrays (orbax)."""


def explanation_template(env, cfg: ExplainConfig) -> Explanation:
    """An Explanation of abstract arrays (``jax.ShapeDtypeStruct``) with the shapes that
    ``run_explanation(env, ..., cfg, ...)`` produces: the template for :func:`load_explanation`."""
    irl = MLIRL(cfg.irl, env)
    O, A, T, m = env.observation_size, env.action_size, env.episode_length, cfg.num_demos
    E = int(cfg.mc.time_feature) + 2 * int(cfg.mc.delay_features)
    K = cfg.misleading.top_k
    f32 = lambda *shape: jax.ShapeDtypeStruct(shape, jnp.float32)
    i32 = lambda *shape: jax.ShapeDtypeStruct(shape, jnp.int32)
    key = jax.random.PRNGKey(0)
    q_net = q_net_of(cfg.mc)
    reward = RewardParams(jax.eval_shape(irl.net.init, key, f32(1, O), f32(1, A)), f32(O), f32(O))
    actor = jax.eval_shape(irl.sac.nets.actor.init, key, f32(1, O))
    q = QParams(jax.eval_shape(q_net.module.init, key, f32(1, O + A + E)), f32(O + A + E),
                f32(O + A + E), f32(), f32())
    if q_net.ensemble > 1:  # a leading member axis on every leaf
        n = q_net.ensemble
        q = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct((n,) + x.shape, x.dtype), q)
    pairs = MisleadingPairs(level=f32(K), index=i32(K), traj=i32(K), step=i32(K), obs=f32(K, O),
                            action=f32(K, A), best_action=f32(K, A), q_action=f32(K),
                            q_best=f32(K), ok=f32(K))
    cost = CostParams(centers=f32(K, O + A), center_ok=f32(K), mean=f32(O + A), std=f32(O + A),
                      weight=f32(O + A), bandwidth=f32(), c_max=f32(), cutoff=f32())
    return Explanation(reward_params=reward, reward_scale=RewardScale(f32(), f32()),
                       actor_params=actor, q_params=q, pairs=pairs, cost_params=cost,
                       level=f32(m, T), reward_net=irl.net, sac_nets=irl.sac.nets, q_net=q_net)


def save_explanation(out_dir, ex: Explanation) -> Path:
    """Write the Explanation's arrays (orbax) and metrics under ``out_dir/explanation_state``."""
    from utility_jax.checkpoint import save_checkpoint

    metrics = {k: v for k, v in ex.metrics.items() if isinstance(v, (int, float, bool, str))}
    return save_checkpoint(Path(out_dir) / STATE_DIR, 0, ex, {"metrics": metrics}, keep=1)


def load_explanation(out_dir, env, cfg: ExplainConfig) -> Explanation:
    """The Explanation that ``run_explanation(env, ..., cfg, out_dir, ...)`` saved (raises
    ``CheckpointError`` saying what to do when it is missing or does not match ``cfg``)."""
    from utility_jax.checkpoint import latest_checkpoint, read_meta, restore_checkpoint
    from utility_jax.errors import CheckpointError

    path = latest_checkpoint(Path(out_dir) / STATE_DIR)
    if path is None:
        raise CheckpointError(f"no saved explanation under {out_dir}/{STATE_DIR}: run the "
                              "explanation stage first")
    members = saved_q_ensemble(out_dir)
    if members is not None and members != cfg.mc.q_ensemble:
        cfg = dataclasses.replace(cfg, mc=dataclasses.replace(cfg.mc, q_ensemble=members))
    ex = restore_checkpoint(path, explanation_template(env, cfg))
    return ex.replace(metrics=read_meta(path).get("metrics", {}))


def saved_q_ensemble(out_dir) -> int | None:
    """The number of Q_omega members of the explanation saved in ``out_dir`` (from its
    explanation.json; 1 for explanations written before the ensemble existed), or None when
    there is no readable explanation.json."""
    try:
        mc = json.loads((Path(out_dir) / "explanation.json").read_text())["config"]["explain"]["mc"]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return int(mc.get("q_ensemble", 1))


def explain_preset(name: str) -> ExplainConfig:
    """Named budgets of the explanation stage.

    ``gpu``: the defaults (delayed MJX tasks on one GPU: ML-IRL with 64 envs x 40 iterations of 50
    SAC steps, 512 x 16 x 4 Monte-Carlo rollouts); ``cpu``: a few minutes on 2 CPU cores for the
    probes and point_mass; ``tiny``: seconds, for tests.
    """
    from utility_jax.agents.train import SACConfig

    if name == "gpu":
        return ExplainConfig()
    if name == "cpu":
        sac = SACConfig(num_envs=8, batch_size=128, grad_updates_per_step=2, buffer_size=20_000,
                        learning_starts=64, total_env_steps=64 + 8 * 50 * 30, steps_per_chunk=50,
                        eval_episodes=16, hidden=(64, 64))
        return ExplainConfig(
            irl=IRLConfig(sac=sac, reward_hidden=(32, 32), policy_episodes=16),
            mc=MCQConfig(num_states=256, rollout_episodes=8, q_hidden=(128, 128), q_steps=2000))
    if name == "tiny":
        sac = SACConfig(num_envs=4, batch_size=32, grad_updates_per_step=1, buffer_size=2048,
                        learning_starts=32, total_env_steps=32 + 4 * 10 * 3, steps_per_chunk=10,
                        eval_episodes=4, hidden=(16, 16))
        return ExplainConfig(
            num_demos=3,
            irl=IRLConfig(sac=sac, reward_hidden=(16,), policy_episodes=4),
            mc=MCQConfig(num_states=16, demo_state_fraction=0.5, policy_actions=1,
                         uniform_actions=2, num_rollouts=2, rollout_episodes=2, q_hidden=(16, 16),
                         q_steps=50, q_batch=32, eval_every=10, q_ensemble=2),
            misleading=MisleadingConfig(top_k=4, policy_candidates=2, uniform_candidates=4,
                                        ascent_starts=1, ascent_steps=2, pair_batch=32),
            progress=False)
    raise ValueError(f"unknown explain preset {name!r}; choose gpu, cpu or tiny")


def _as_dict(x: Any) -> Any:
    """NamedTuples (nested) to dicts of host values, for the JSON config record."""
    if hasattr(x, "_asdict"):
        return {k: _as_dict(v) for k, v in x._asdict().items()}
    return jax.device_get(x)


def _log(msg: str, on: bool) -> None:
    if on:
        print(f"[explain] {msg}", flush=True)


def _seed_map(f: Callable, in_axes: tuple, batched: bool) -> Callable:
    """``f`` mapped over the leading seed axis of the arguments whose ``in_axes`` entry is 0 (the
    others, ``None``, are shared by all seeds); every output gets the seed axis.

    ``batched``: ``jax.vmap``. Otherwise the batch holds one seed, and ``f`` runs unbatched on it
    (seed 0 sliced off, the axis put back on the outputs), i.e. exactly the single-seed program."""
    if batched:
        return jax.vmap(f, in_axes=in_axes)

    def one(*args):
        args = [a if ax is None else jax.tree_util.tree_map(lambda x: x[0], a)
                for a, ax in zip(args, in_axes, strict=True)]
        return jax.tree_util.tree_map(lambda x: x[None], f(*args))

    return one


def _seed(tree: Any, i: int) -> Any:
    """Seed ``i`` of a pytree batched on a leading seed axis."""
    return jax.tree_util.tree_map(lambda x: x[i], tree)


def _per_seed(d: dict, num_seeds: int) -> list[dict]:
    """A dict of [S] arrays to S dicts of python floats (one device-to-host copy)."""
    host = jax.device_get(d)
    return [{k: float(v[i]) for k, v in host.items()} for i in range(num_seeds)]


def _fmt(recs: list[dict], name: str, spec: str = ".2f") -> str:
    """``name`` of every seed's record: ``1.23`` for one seed, ``[1.23, 4.56]`` for several."""
    vals = [format(r[name], spec) for r in recs]
    return vals[0] if len(vals) == 1 else "[" + ", ".join(vals) + "]"


IRL_PROGRESS = "irl_progress"
"""The folder (in the first seed's output folder) of ML-IRL's state during the stage."""

COMPILE_NOTE_S = 10.0
"""A program whose compile took this long or longer is logged as its compile ends (the GPU's
T = 1000 programs took 35-153 s each, session 66)."""


def _irl_fingerprint(cfg: ExplainConfig, hp: ExplainHParams, keys: jax.Array, actors: Any,
                     outs: list[Path]) -> str:
    """What ML-IRL's iterations depend on (its config and hyperparameters, the keys, the agents
    whose demonstrations it imitates, how many, and the output folders): a saved state is resumed
    only when it matches. The demonstrations themselves are saved with the state, not hashed: a
    device that is not bit-reproducible (a GPU; the dev CPU under other XLA flags, session 68)
    collects slightly different ones when the stage runs again."""
    h = hashlib.sha256()
    h.update(json.dumps(dataclasses.asdict(cfg.irl), sort_keys=True, default=str).encode())
    h.update(json.dumps([cfg.num_demos, [str(o.resolve()) for o in outs]]).encode())
    for x in jax.tree_util.tree_leaves((hp.irl, keys, actors)):
        a = np.asarray(jax.device_get(x))
        h.update(str((a.shape, a.dtype)).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _resume_irl(ckpt_dir: Path, fingerprint: str, n_it: int, template: Any, outs: list[Path],
                progress: bool) -> tuple[int, Any, list[list[dict]]]:
    """(iterations done, the saved (ML-IRL state, demonstrations), each seed's metric lines) of
    the state saved in ``ckpt_dir`` (``template``'s structure) when it matches ``fingerprint``;
    (0, None, []) when there is none, it is of another configuration, unreadable, or its metric
    lines are missing."""
    from utility_jax.checkpoint import latest_checkpoint, read_meta, restore_checkpoint
    from utility_jax.errors import CheckpointError

    path = latest_checkpoint(ckpt_dir)
    if path is None:
        return 0, None, []
    try:
        meta = read_meta(path)
        done = int(meta["index"])
        if meta.get("fingerprint") != fingerprint or not 0 < done <= n_it:
            _log(f"ML-IRL: the saved state in {ckpt_dir} is of another configuration, agent or "
                 "key: ML-IRL starts again", progress)
            return 0, None, []
        lines = [(o / "irl_metrics.jsonl").read_text().splitlines()[:done] for o in outs]
        if any(len(ln) < done for ln in lines):
            raise CheckpointError(f"irl_metrics.jsonl has fewer than {done} lines")
        histories = [[json.loads(x) for x in ln] for ln in lines]
        state = restore_checkpoint(path, template)
    except (CheckpointError, OSError, ValueError, KeyError) as e:
        _log(f"ML-IRL: the saved state in {ckpt_dir} cannot be resumed ({e}): ML-IRL starts "
             "again", progress)
        return 0, None, []
    _log(f"ML-IRL: resumed after iteration {done}/{n_it} from {path}, with the demonstrations "
         "it was made from", progress)
    return done, state, histories


def _explain(env, policy_fn: PolicyFn, actors: Any, cfg: ExplainConfig, out_dirs: list,
             keys: jax.Array, hp: ExplainHParams, batched: bool) -> list[Explanation]:
    """``_explain_with`` and a pool of compile threads, whose unstarted compiles are dropped if
    the stage fails or is interrupted."""
    def on_wait(name: str, waited: float) -> None:
        _log(f"waiting for the compile of {name} ({waited:.0f} s so far)", cfg.progress)

    def on_compiled(prog: Program) -> None:
        big = prog.run_bytes is not None and prog.run_bytes >= MEMORY_CHECK_MIN_BYTES
        if prog.compile_s >= COMPILE_NOTE_S or big:
            mem = f", {prog.run_bytes / 2.0**30:.1f} GiB of device memory a run" if big else ""
            _log(f"compiled {prog.name} in {prog.compile_s:.0f} s{mem}", cfg.progress)

    with AheadOfTime(cfg.compile_workers, on_wait=on_wait, on_compiled=on_compiled) as aot:
        return _explain_with(aot, env, policy_fn, actors, cfg, out_dirs, keys, hp, batched)


def _explain_with(aot: AheadOfTime, env, policy_fn: PolicyFn, actors: Any, cfg: ExplainConfig,
                  out_dirs: list, keys: jax.Array, hp: ExplainHParams,
                  batched: bool) -> list[Explanation]:
    """The stage for S seeds (the leading axis of ``actors`` and ``keys``): every numerical step
    is one jitted program for all seeds (``_seed_map``), then one report per seed.

    All programs are traced first, each on the previous one's output shapes, and compiled in
    background threads (``utility_jax.aot``), so that their XLA compiles overlap; then they run
    in order."""
    cfg.validate()
    S = len(out_dirs)
    outs = [Path(o) for o in out_dirs]
    for o in outs:
        o.mkdir(parents=True, exist_ok=True)
    sm = lambda f, *in_axes: jax.jit(_seed_map(f, in_axes, batched))
    k_demo, k_irl, k_eval, k_mc, k_q, k_mis, k_fid = sm(
        lambda k: tuple(jax.random.split(k, 7)), 0)(keys)
    times: dict[str, float] = {}
    t_all = time.perf_counter()

    # ---- the stage's programs, traced now and compiled ahead of time -------------------------
    t = time.perf_counter()

    def ahead(name: str, f: Callable, in_axes: tuple, *args, donate: tuple = (),
              hint: str = "") -> Program:
        fn = jax.jit(_seed_map(f, in_axes, batched), donate_argnums=donate)
        return aot.submit(fn, *args, name=name, hint=hint)

    irl = MLIRL(cfg.irl, env)
    pf = irl.policy_fn()
    pf_mode = irl.policy_fn(deterministic=True)
    q_net = q_net_of(cfg.mc)
    E, R, M_d = cfg.irl.sac.eval_episodes, cfg.mc.rollout_episodes, cfg.num_demos

    p_demos = ahead("demonstrations", lambda a, k: collect_demos(
        env, lambda o, kk: policy_fn(a, o, kk), k, cfg.num_demos), (0, 0), actors, k_demo)
    demos_ = p_demos.out_info
    T = int(demos_.obs.shape[-2])
    p_init = ahead("irl_init", irl.init, (0, 0, None), k_irl, demos_, hp.irl)
    st_ = p_init.out_info
    p_iter = ahead("irl_iteration", irl.iteration, (0, 0, None), st_, demos_, hp.irl,
                   donate=(0,))
    p_scale = ahead("reward_scale", irl.reward_scale, (0, 0), st_, demos_)
    actor_ = st_.sac.params.actor

    # pi_hat episodes, one program for every later use of fresh pi_hat episodes: E
    # deterministic ones (imitation: pi_hat's return), R stochastic ones with snapshots (the
    # regression set's non-demo states), m stochastic ones (J_c of pi_hat, the budget
    # reference): one env-step program to compile instead of three.
    p_ph = ahead("pi_hat_episodes", lambda a, k: mode_and_sample_episodes(
        env, pf, pf_mode, a, k, E, R + M_d, T), (0, 0), actor_, k_eval)

    def imitation_and_split(s_, d, ph):
        ph_eval = take_trajectories(ph, 0, E)
        imitation = irl.imitation_metrics(s_, d, eval_returns=ph_eval.returns())
        return imitation, take_trajectories(ph, E, E + R), take_trajectories(ph, E + R, E + R + M_d)

    p_imit = ahead("imitation", imitation_and_split, (0, 0, 0), st_, demos_, p_ph.out_info)
    _, ph_mc_, ph_cost_ = p_imit.out_info
    p_mc = ahead("mc_rollouts", lambda p, d, k, e: build_regression_set(
        env, pf, p, d, k, cfg.mc, pol=e), (0, 0, 0, 0), actor_, demos_, k_mc, ph_mc_)
    p_q = ahead("q_fit", lambda d, k, h: fit_q(d, k, cfg.mc, h), (0, 0, None),
                p_mc.out_info, k_q, hp.mc)
    q_params_ = p_q.out_info[0]

    def low_level(qp, a, d: Demos, ph: Demos, k, h_mis, h_cost):
        m_demos = d.num_trajectories
        fl = flatten_pairs(d)
        feat = q_features(env, d.states, cfg.mc).reshape(m_demos * T, -1)
        lv = misleading_level(q_net.apply, qp, fl["obs"], fl["action"], feat, k, pf, a,
                              cfg.misleading, h_mis)
        pairs = top_k_pairs(lv, fl["obs"], fl["action"], fl["valid"], T, cfg.misleading.top_k)
        cost = make_cost(pairs.obs, pairs.action, pairs.ok, fl["obs"], fl["action"], fl["valid"],
                         cfg.cost, h_cost)
        level = (lv.level * fl["valid"]).reshape(m_demos, T)
        vl = fl["valid"] > 0
        n_valid = jnp.sum(vl)
        stats = dict(
            level_mean=jnp.sum(jnp.where(vl, lv.level, 0.0)) / n_valid,
            level_median=jnp.nanmedian(jnp.where(vl, lv.level, jnp.nan)),
            level_max=jnp.max(jnp.where(vl, lv.level, -jnp.inf)),
            level_topk_min=jnp.min(jnp.where(pairs.ok > 0, pairs.level, jnp.inf)),
            fraction_misleading=jnp.sum(vl & (lv.level > 0)) / n_valid,
            cost_bandwidth=cost.bandwidth,
            cost_return_demos=cost_return(cost, d.obs, d.action, d.step, cfg.mc.discount, d.valid))
        # J_c of the stochastic pi_hat, where the improvement starts (its budget reference):
        # fresh episodes, as many as there are demonstrations.
        stats["cost_return_pi_hat"] = cost_return(cost, ph.obs, ph.action, ph.step,
                                                  cfg.mc.discount, ph.valid)
        return pairs, cost, level, stats

    p_low = ahead("misleading", low_level, (0, 0, 0, 0, 0, None, None), q_params_, actor_,
                  demos_, ph_cost_, k_mis, hp.misleading, hp.cost,
                  hint=f"Score fewer demonstration pairs at once: --misleading-pair-batch N "
                       f"(MisleadingConfig.pair_batch, now {cfg.misleading.pair_batch}; "
                       f"0 is all {cfg.num_demos * T} at once); ML-IRL resumes from its saved "
                       f"state.")
    pairs_ = p_low.out_info[0]
    p_fid = None
    if cfg.fidelity_rollouts > 0:
        p_fid = ahead("fidelity", lambda a, d, p, k: fidelity_check(
            env, pf, a, d, p.traj, p.step, p.action, p.best_action, p.ok, k,
            cfg.fidelity_rollouts, cfg.mc.discount, cfg.mc.reward, cfg.mc.rollout_batch),
            (0, 0, 0, 0), actor_, demos_, pairs_, k_fid)
    p_rhat = ahead("r_hat_scaled", lambda rp, sc, d: sc.scale * apply_reward(
        irl.net, rp, d.obs, d.action) + sc.shift, (0, 0, 0), st_.reward_params,
        p_scale.out_info, demos_)
    times["time_trace_s"] = time.perf_counter() - t

    # ---- demonstrations (or those of a saved ML-IRL state, with it) ---------------------------
    from utility_jax.checkpoint import save_checkpoint

    n_it = irl.num_iterations
    every_s = cfg.irl_checkpoint_s
    ckpt_dir = outs[0] / IRL_PROGRESS
    fingerprint = _irl_fingerprint(cfg, hp, keys, actors, outs) if every_s is not None else ""
    done, saved, histories = (_resume_irl(ckpt_dir, fingerprint, n_it, (st_, demos_), outs,
                                          cfg.progress)
                              if every_s is not None else (0, None, []))
    t = time.perf_counter()
    if done:
        st, demos = saved
    else:
        demos = jax.block_until_ready(p_demos(actors, k_demo))
    times["time_demos_s"] = time.perf_counter() - t
    demo_returns = _per_seed({"r": jnp.sum(demos.dense_reward * demos.valid, axis=-1).mean(-1)}, S)
    _log(f"{cfg.num_demos} demonstrations, mean return {_fmt(demo_returns, 'r')} (programs "
         f"traced in {times['time_trace_s']:.0f} s, demonstrations {times['time_demos_s']:.0f} s)",
         cfg.progress)

    # ---- high level: ML-IRL ------------------------------------------------------------------
    t = time.perf_counter()
    if done == 0:
        shutil.rmtree(ckpt_dir, ignore_errors=True)
        st = p_init(k_irl, demos, hp.irl)
        histories = [[] for _ in range(S)]
    with contextlib.ExitStack() as stack:
        files = [stack.enter_context((o / "irl_metrics.jsonl").open("w")) for o in outs]
        for f, hist in zip(files, histories, strict=True):
            f.writelines(json.dumps(rec) + "\n" for rec in hist)
        t_saved = time.perf_counter()
        for i in range(done, n_it):
            st, m = p_iter(st, demos, hp.irl)
            recs = _per_seed(m, S)
            if i == done:
                _log(f"ML-IRL iteration {i + 1}/{n_it} done {time.perf_counter() - t:.0f} s "
                     f"after ML-IRL began (of which {p_init.waited_s + p_iter.waited_s:.0f} s "
                     f"waiting for its compiles)", cfg.progress)
            for f, hist, rec in zip(files, histories, recs, strict=True):
                hist.append(rec)
                f.write(json.dumps(rec) + "\n")
                f.flush()
            if every_s is not None and (time.perf_counter() - t_saved >= every_s
                                        or i + 1 == n_it):
                # Before the next iteration donates ``st`` (the save is synchronous); after the
                # last one too, so that a stage that fails later (out of device memory in the
                # misleading level, session 67) goes on after ML-IRL when run again.
                save_checkpoint(ckpt_dir, i + 1, (st, demos),
                                {"fingerprint": fingerprint, "num_iterations": n_it}, keep=1)
                t_saved = time.perf_counter()
            if cfg.progress and (i + 1) % max(1, n_it // 10) == 0:
                _log(f"ML-IRL {i + 1}/{n_it}: stochastic pi_hat return "
                     f"{_fmt(recs, 'pi_hat_return_stochastic')}, "
                     f"J {_fmt(recs, 'irl_objective', '.3f')}, {time.perf_counter() - t:.0f}s", True)
    scale = p_scale(st, demos)
    actor = st.sac.params.actor
    times["time_irl_s"] = time.perf_counter() - t

    # ---- pi_hat episodes ---------------------------------------------------------------------
    t = time.perf_counter()
    ph = jax.block_until_ready(p_ph(actor, k_eval))
    imitation, ph_mc, ph_cost = p_imit(st, demos, ph)
    imitation = _per_seed(imitation, S)
    times["time_pi_hat_episodes_s"] = time.perf_counter() - t
    _log(f"imitation: agent {_fmt(imitation, 'agent_return')}, pi_hat "
         f"{_fmt(imitation, 'pi_hat_return')}, log-lik {_fmt(imitation, 'log_likelihood', '.3f')}, "
         f"action error {_fmt(imitation, 'action_error', '.3f')} (ML-IRL "
         f"{times['time_irl_s']:.0f} s, pi_hat's episodes {times['time_pi_hat_episodes_s']:.0f} s)",
         cfg.progress)

    # ---- low level: Monte-Carlo Q, regression, misleading level ------------------------------
    t = time.perf_counter()
    data = jax.block_until_ready(p_mc(actor, demos, k_mc, ph_mc))
    times["time_mc_rollouts_s"] = time.perf_counter() - t
    t = time.perf_counter()
    q_params, q_metrics = p_q(data, k_q, hp.mc)
    q_metrics = _per_seed(q_metrics, S)
    times["time_q_fit_s"] = time.perf_counter() - t
    _log(f"Q_omega: held-out R^2 {_fmt(q_metrics, 'q_r2_heldout', '.3f')} "
         f"(noise ceiling {_fmt(q_metrics, 'q_r2_ceiling_heldout', '.3f')}; Monte-Carlo "
         f"rollouts {times['time_mc_rollouts_s']:.0f} s, fit {times['time_q_fit_s']:.0f} s)",
         cfg.progress)

    t = time.perf_counter()
    pairs, cost, level, low = p_low(q_params, actor, demos, ph_cost, k_mis, hp.misleading,
                                    hp.cost)
    low_metrics = _per_seed(low, S)
    times["time_misleading_s"] = time.perf_counter() - t

    fid_pairs: list[dict | None] = [None] * S
    if p_fid is not None:
        t = time.perf_counter()
        fid = p_fid(actor, demos, pairs, k_fid)
        per_pair = jax.device_get({k: fid.pop(k) for k in ("q_mc_action", "q_mc_best")})
        fid_pairs = [_seed(per_pair, i) for i in range(S)]
        for lm, fm in zip(low_metrics, _per_seed(fid, S), strict=True):
            lm.update(fm)
        times["time_fidelity_s"] = time.perf_counter() - t

    # ---- report ------------------------------------------------------------------------------
    t = time.perf_counter()
    r_hat_scaled = p_rhat(st.reward_params, scale, demos)
    batch = Explanation(reward_params=st.reward_params, reward_scale=scale, actor_params=actor,
                        q_params=q_params, pairs=pairs, cost_params=cost, level=level,
                        reward_net=irl.net, sac_nets=irl.sac.nets, q_net=q_net)
    exs, all_metrics = [], []
    for i, out in enumerate(outs):
        ex, d_i, r_i = _seed(batch, i), _seed(demos, i), r_hat_scaled[i]
        metrics: dict[str, Any] = {}
        metrics.update(imitation[i])
        metrics.update(q_metrics[i])
        metrics.update(low_metrics[i])
        metrics.update(reward_scale=float(ex.reward_scale.scale),
                       reward_shift=float(ex.reward_scale.shift),
                       irl_iterations=n_it, irl_env_steps=int(cfg.irl.sac.total_env_steps),
                       irl_resumed_after=done, irl_policy_samples=irl.samples_mode(T),
                       mc_rollouts=int(cfg.mc.num_pairs * cfg.mc.num_rollouts),
                       mc_env_steps=int(cfg.mc.num_pairs * cfg.mc.num_rollouts * T))
        metrics["viewer_written"] = _plot_report(out, env, cfg, d_i, r_i, ex, histories[i],
                                                 metrics)
        exs.append(ex)
        all_metrics.append(metrics)
    times["time_report_s"] = time.perf_counter() - t
    times["time_total_s"] = time.perf_counter() - t_all
    for i, (out, ex, metrics) in enumerate(zip(outs, exs, all_metrics, strict=True)):
        metrics.update(times)
        metrics["batched_seeds"] = S
        metrics["aot_fallbacks"] = aot.fallbacks
        metrics.update({f"compile_s_{k}": v for k, v in aot.compile_seconds().items()})
        metrics.update({f"memory_gib_{k}": v for k, v in aot.memory_gib().items()})
        report.write_explanation_json(
            out / "explanation.json", task=str(getattr(env, "task", "?")), pairs=ex.pairs,
            demos=_seed(demos, i), r_hat_scaled=r_hat_scaled[i], metrics=metrics,
            reward_scale=ex.reward_scale, cost_params=ex.cost_params,
            config={"explain": dataclasses.asdict(cfg), "hparams": _as_dict(hp)},
            pair_extras=fid_pairs[i])
        exs[i] = ex.replace(metrics=metrics)
        save_explanation(out, exs[i])
    shutil.rmtree(ckpt_dir, ignore_errors=True)
    where = outs[0] if S == 1 else f"{S} folders ({outs[0]}, ...)"
    _log(f"wrote {where}: explanation.json, pictures and {STATE_DIR}/ in "
         f"{time.perf_counter() - t_all:.1f}s", cfg.progress)
    return exs


def _plot_report(out: Path, env, cfg: ExplainConfig, demos: Demos, r_hat_scaled, ex: Explanation,
                 history: list[dict], metrics: dict) -> bool:
    """The pictures (and the optional viewer) of one seed's explanation; True if the viewer was
    written (a viewer failure is recorded in ``metrics["viewer_error"]``)."""
    report.plot_rewards(out / "rewards.png", demos, r_hat_scaled, ex.pairs)
    report.plot_levels(out / "misleading.png", ex.level, demos.valid, ex.pairs)
    report.plot_trajectories(out / "trajectories.png", env, demos, ex.pairs,
                             velocity_actions=getattr(env, "task", "") == "point_mass")
    report.plot_irl_curve(out / "irl_curve.png", history, metrics["agent_return"],
                          metrics.get("pi_hat_return"))
    if not cfg.viewer:
        return False
    try:
        return report.write_viewer(out / "demo_viewer.html", env, demos, ex.pairs)
    except Exception as e:  # noqa: BLE001 - the viewer is optional; the report must not fail
        metrics["viewer_error"] = repr(e)
        _log(f"demo viewer not written: {e!r}", cfg.progress)
        return False


def run_explanation(env, policy: Policy, cfg: ExplainConfig, out_dir, key: jax.Array,
                    hp: ExplainHParams = ExplainHParams()) -> Explanation:
    """Explain the black-box agent ``policy(obs[B, O], key) -> action[B, A]`` on ``env`` and write
    the report into ``out_dir`` (see ``utility_jax.explain.report``). Returns the Explanation.

    The single-seed case of :func:`run_explanation_batched` (same code, the programs unbatched)."""
    return _explain(env, lambda _actor, obs, k: policy(obs, k), jnp.zeros((1,)), cfg, [out_dir],
                    key[None], hp, batched=False)[0]


def run_explanation_batched(env, policy_fn: PolicyFn, actors: Any, cfg: ExplainConfig,
                            out_dirs: list, keys: jax.Array,
                            hp: ExplainHParams = ExplainHParams()) -> list[Explanation]:
    """:func:`run_explanation` for S agents at once, vmapped over the seed axis.

    Args:
      env: the env (one, shared by all seeds).
      policy_fn: the agent's parameterised black-box policy ``policy_fn(actor, obs[B, O], key) ->
        action[B, A]``; seed i's agent is ``policy(obs, key) = policy_fn(actor_i, obs, key)``.
      actors: the per-seed actor parameters, stacked on a leading seed axis of size S.
      cfg: the stage's configuration (shared).
      out_dirs: S output folders, one report each (as ``run_explanation`` writes it).
      keys: [S] PRNG keys (e.g. ``jnp.stack([jax.random.PRNGKey(k) for k in ...])``).
      hp: the sweepable scalars (shared).

    Every numerical step (demonstrations, ML-IRL init and each iteration, imitation metrics,
    reward scale, the Monte-Carlo regression set, the Q regression, the misleading level / top-K /
    cost, J_c on D, the optional fidelity check) is one ``jax.vmap``-ed jitted program for all
    seeds, compiled once; ML-IRL stays a host loop over iterations. Seed i's Explanation equals
    ``run_explanation(env, partial(policy_fn, actor_i), cfg, out_dirs[i], keys[i], hp)`` up to
    float rounding. The ``time_*_s`` metrics are for the whole batch (``batched_seeds`` = S).
    Returns the S Explanations.
    """
    S = len(out_dirs)
    if S < 1:
        raise ValueError("run_explanation_batched needs at least one output folder")
    if len({str(Path(o).resolve()) for o in out_dirs}) != S:
        raise ValueError(f"out_dirs must be {S} distinct folders, got {list(map(str, out_dirs))}")
    lead = {int(x.shape[0]) for x in jax.tree_util.tree_leaves(actors)}
    keys = keys if isinstance(keys, jax.Array) else jnp.asarray(keys)
    if lead != {S} or keys.shape[0] != S:
        raise ValueError(f"{S} out_dirs, but actors have leading axes {sorted(lead)} and keys "
                         f"{keys.shape[0]}: stack one actor and one key per seed")
    return _explain(env, policy_fn, actors, cfg, out_dirs, keys, hp, batched=True)
