"""The staged end-to-end UTILITY job behind ``python -m utility_jax.run``.

agent (SAC, PPO or TD3; vmapped seeds) -> evaluate -> explain (vmapped seeds: demos, ML-IRL, MC Q,
misleading pairs, cost) -> each requested method in turn (UTILITY and its ablations from pi_hat;
the "<agent> continued" control, RICE, SIL, LIR from the agent's state; same env-step budget,
vmapped seeds) -> report. Every stage writes into the run directory and is skipped or resumed when
its outputs are already there, so an interrupted run continues where it stopped.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from utility_jax.agents.runner import run_chunks, seed_keys
from utility_jax.agents.sac import policy_sample
from utility_jax.agents.train import SAC, sweep_hparams
from utility_jax.improve import ImproveConfig, ImproveContext, ImproveHParams, Improver
from utility_jax.report.metrics import read_jsonl

UTILITY_VARIANTS = {"utility": "utility", "shaping-only": "shaping_only",
                    "constraint-only": "constraint_only", "shaping-no-diff": "shaping_no_diff",
                    "rice-constraint": "constraint_only"}
"""Methods run by UTILITY's triple loop (from pi_hat), with the Improver variant each uses.
``rice-constraint`` is the constraint-only variant with the cost built from RICE's critical
states (paper Table 3)."""

BASELINES = {"rice": "rice", "sil": "sil", "lir": "lir"}
"""Methods that fine-tune the agent's whole state with the agent's own algorithm (SAC, TD3 or
PPO), with their ``utility_jax.baselines`` name (``sac``, the control, continues the agent with
its own algorithm alone)."""

METHODS: tuple[str, ...] = ("sac", "utility", "rice", "sil", "lir", "shaping-only",
                            "constraint-only", "shaping-no-diff", "rice-constraint")
"""Every improvement method of ``--methods`` (``sac`` = SAC continued, the control)."""

METHOD_LABELS = {"sac": "SAC continued", "utility": "UTILITY", "rice": "RICE", "sil": "SIL",
                 "lir": "LIR", "shaping-only": "shaping only", "constraint-only": "constraint only",
                 "shaping-no-diff": "shaping without r - r_hat", "rice-constraint": "RICE+constraint"}
"""Report names of the methods (for a SAC agent; see ``method_label``)."""

ALGOS = ("sac", "ppo", "td3")
"""Base-agent algorithms of ``--agent-algo``."""

SAC_ONLY = ("rice-constraint",)
"""Methods built on the SAC agent's own networks (not run for PPO/TD3 agents)."""

METHOD_ALGOS: dict[str, tuple[str, ...]] = {
    **{m: ALGOS for m in ("sac", "utility", "shaping-only", "constraint-only", "shaping-no-diff")},
    # RICE, SIL and LIR fine-tune the agent's whole state with the agent's own algorithm.
    "rice": ("sac", "td3", "ppo"), "sil": ("sac", "td3", "ppo"), "lir": ("sac", "td3", "ppo"),
    **{m: ("sac",) for m in SAC_ONLY},
}
"""The agent algorithms each method of ``METHODS`` is implemented for (the baselines' entries
match ``utility_jax.baselines.METHOD_ALGOS``)."""


def agent_label(algo: str = "sac") -> str:
    """Report name of the base agent, e.g. "SAC agent"."""
    return f"{algo.upper()} agent"


def method_label(method: str, algo: str = "sac") -> str:
    """Report name of ``method`` when the base agent is trained by ``algo`` ("sac" is then
    "<ALGO> continued": the agent's own algorithm trained on for the same env steps)."""
    return f"{algo.upper()} continued" if method == "sac" else METHOD_LABELS[method]


def method_dir(method: str) -> str:
    """Sub-folder of the run directory that holds ``method``'s outputs."""
    return {"utility": "improve", "sac": "continued"}.get(method, method)


def check_methods(methods, algo: str = "sac") -> tuple[str, ...]:
    """Validate a list of method names for an agent trained by ``algo`` (ValueError saying what
    to do); keeps order, drops repeats."""
    out: list[str] = []
    for m in methods:
        if m not in METHODS:
            raise ValueError(f"unknown method {m!r}; choose from {', '.join(METHODS)}")
        if algo not in METHOD_ALGOS[m]:
            ok = [x for x in METHODS if algo in METHOD_ALGOS[x]]
            need = " or ".join(f"--agent-algo {a}" for a in METHOD_ALGOS[m])
            raise ValueError(f"method {m!r} is implemented for {'/'.join(METHOD_ALGOS[m]).upper()}"
                             f" agents, not for a {algo.upper()} agent: use {need}, or choose "
                             f"from {', '.join(ok)}")
        if m not in out:
            out.append(m)
    if not out:
        raise ValueError(f"no method given; choose from {', '.join(METHODS)}")
    return tuple(out)


BUDGET_REFERENCES = ("pi_hat", "demos")
"""Whose J_c the cost budget b is a fraction of (PipelineConfig.budget_reference)."""

DEMO_POLICIES = ("deterministic", "stochastic")
"""Which policy of the agent is demonstrated to the explanation (PipelineConfig.demo_policy)."""


def reference_cost_return(explanation, reference: str) -> float:
    """J_c that the budget is a fraction of: the explanation's ``cost_return_pi_hat`` (J_c of
    the stochastic pi_hat on fresh episodes) or ``cost_return_demos`` (of the agent's
    demonstrations). Raises ValueError for another reference."""
    if reference not in BUDGET_REFERENCES:
        raise ValueError(f"unknown budget reference {reference!r}; choose one of "
                         f"{', '.join(BUDGET_REFERENCES)}")
    m = explanation.metrics
    if reference == "pi_hat" and "cost_return_pi_hat" not in m:
        raise ValueError("this explanation predates cost_return_pi_hat: rerun the explanation "
                         "stage (delete <run>/explain) or use --budget-reference demos")
    return float(m[f"cost_return_{reference}"])


@dataclasses.dataclass(frozen=True)
class PipelineConfig:
    """Budgets of every stage (static)."""

    agent: Any
    """Config of the base agent that is explained and improved (SACConfig, PPOConfig or
    TD3Config, matching ``agent_algo``)."""
    explain_preset: str
    """Preset of the explanation stage (see utility_jax.explain.explain_preset)."""
    improve: ImproveConfig
    """UTILITY's improvement (its sac.total_env_steps is the improvement budget)."""
    budget_fraction: float = 0.5
    """Cost budget b = budget_fraction * J_c of ``budget_reference``."""
    budget_reference: str = "pi_hat"
    """Whose J_c the budget is a fraction of: ``pi_hat`` (the stochastic imitation policy the
    improvement starts from, on fresh episodes) or ``demos`` (the agent's demonstrations)."""
    methods: tuple[str, ...] = ("utility", "sac")
    """Improvement methods to run after the explanation (names of ``METHODS``), one after the
    other, each with the same improvement budget and evaluation."""
    agent_algo: str = "sac"
    """The base agent's algorithm: sac, ppo or td3."""
    method_preset: str = "cpu"
    """Preset of the baselines' own configurations (``utility_jax.baselines.method_config``)."""
    demo_policy: str = "deterministic"
    """Which policy of the agent the demonstrations show: ``deterministic`` (the policy whose
    ground-truth return is reported as the agent's, tanh of the mean for SAC) or ``stochastic``
    (its sampled actions, the behaviour it was trained with). See docs/explain.md."""
    theta_lr: float | None = None
    """Adam step of the outer ascent on theta for the shaped variants (None: ImproveHParams's
    default, 1e-3)."""
    improve_init_alpha: float | str | None = None
    """Starting entropy temperature of the improvement stage's inner SAC, learned from there
    (None: SACHParams's default, 1.0; ``"agent"``: each seed's SAC agent's temperature after
    its last chunk, `agent_final_alpha`)."""
    irl_iterations: int | None = None
    """ML-IRL iterations of the explanation stage (None: the explanation preset's)."""
    irl_objective: str | None = None
    """Normalisation of ML-IRL's reward objective, ``"step"`` or ``"episode"``
    (`IRLConfig.objective`; None: the explanation preset's, ``"step"``)."""
    irl_reward_lr: float | None = None
    """Adam step of ML-IRL's reward network (None: IRLHParams's default, 1e-3)."""
    irl_reward_init_scale: float | None = None
    """Factor on ML-IRL's reward network's initial output layer (None: IRLHParams's default, 1;
    0: r_hat = 0 at the start)."""
    irl_alpha: float | None = None
    """Fixed temperature of ML-IRL's inner SAC (None: IRLHParams's default, 1.0)."""
    misleading_pair_batch: int | None = None
    """Demonstration pairs scored at once by the misleading level (None: the explanation
    preset's `MisleadingConfig.pair_batch`; memory only, the values are the same)."""


def _stack(trees: list[Any]) -> Any:
    return jax.tree_util.tree_map(lambda *x: jnp.stack(x), *trees)


def _index(tree: Any, i: int) -> Any:
    return jax.tree_util.tree_map(lambda x: x[i], tree)


def _per_seed(records: list[dict], seeds: int) -> list[float]:
    last = max(r["chunk"] for r in records)
    return [float(r["eval_return"]) for r in records if r["chunk"] == last][:seeds]


def per_seed_metrics(metrics: list[dict]) -> dict[str, list[float]]:
    """{metric: [value of seed 0, seed 1, ...]} of the numeric metrics that every seed's
    explanation metrics (``metrics``, one dict per seed) have; {} for no seeds."""
    if not metrics:
        return {}
    keys = [k for k, v in metrics[0].items()
            if isinstance(v, (int, float)) and not isinstance(v, bool)
            and all(k in m for m in metrics)]
    return {k: [m[k] for m in metrics] for k in keys}


def _improvement_curve(records: list[dict], start_steps: float) -> dict:
    """A method's evaluation curve for the report: {"env_steps": [C] env steps of its own since
    it started (``start_steps`` subtracted from the recorded counter), "eval_per_seed": [S][C]
    deterministic ground-truth returns, "length_per_seed": [S][C] their mean episode lengths
    (NaN in records from before lengths were recorded)}."""
    from utility_jax.report.pipeline_report import eval_curve

    x, y = eval_curve(records)
    _, n = eval_curve(records, "eval_length")
    return {"env_steps": (x - start_steps).tolist(), "eval_per_seed": y.tolist(),
            "length_per_seed": [[None if np.isnan(v) else float(v) for v in row] for row in n]}


def _final(records: list[dict], seeds: int) -> tuple[float, float]:
    vals = np.array(_per_seed(records, seeds))
    # Sample std (ddof=1) as in the results tables (utility_jax.report.stats); 0 for one seed.
    return float(vals.mean()), float(vals.std(ddof=1)) if vals.size > 1 else 0.0


def continued_config(agent_cfg: Any, improve_cfg: ImproveConfig) -> Any:
    """Config of the "<agent> continued" control and of the baselines: the agent's sizes, the
    improvement's env-step budget and chunking (one chunk = one improvement chunk's env steps, so
    every method is evaluated at the same points). Raises BudgetError when the agent's vector
    step does not divide a chunk."""
    from utility_jax.agents.ppo import PPOConfig
    from utility_jax.errors import BudgetError

    s = improve_cfg.sac
    per_chunk = s.steps_per_chunk * improve_cfg.env_steps_per_iteration
    if isinstance(agent_cfg, PPOConfig):
        it = agent_cfg.steps_per_iteration
        if per_chunk % it:
            raise BudgetError(f"PPO collects {it} env steps per iteration, which does not divide the "
                              f"improvement's {per_chunk} env steps per chunk: choose num_envs * "
                              "unroll_length dividing it")
        return dataclasses.replace(agent_cfg, iterations_per_chunk=per_chunk // it,
                                   total_env_steps=improve_cfg.num_chunks * per_chunk)
    if per_chunk % agent_cfg.num_envs:
        raise BudgetError(f"num_envs={agent_cfg.num_envs} does not divide the improvement's "
                          f"{per_chunk} env steps per chunk")
    return dataclasses.replace(
        agent_cfg, steps_per_chunk=per_chunk // agent_cfg.num_envs,
        total_env_steps=agent_cfg.learning_starts + improve_cfg.num_chunks * per_chunk)


def explain_hparams(cfg: PipelineConfig):
    """The explanation stage's ExplainHParams: the defaults, with ``cfg.irl_reward_lr``,
    ``cfg.irl_reward_init_scale`` and ``cfg.irl_alpha`` (the inner SAC's fixed temperature)
    where given."""
    from utility_jax.explain import ExplainHParams

    hp = ExplainHParams()
    given = {"reward_lr": cfg.irl_reward_lr, "reward_init_scale": cfg.irl_reward_init_scale}
    irl = hp.irl._replace(**{k: v for k, v in given.items() if v is not None})
    if cfg.irl_alpha is not None:  # alpha_lr stays 0: a fixed temperature, as ML-IRL's default
        irl = irl._replace(sac=irl.sac._replace(init_alpha=float(cfg.irl_alpha)))
    return hp._replace(irl=irl)


def explain_config(cfg: PipelineConfig):
    """The explanation stage's ExplainConfig: ``cfg.explain_preset``'s, with progress lines and
    ``cfg.irl_iterations``, ``cfg.irl_objective`` and ``cfg.misleading_pair_batch`` where
    given."""
    from utility_jax.explain import explain_preset

    ecfg = dataclasses.replace(explain_preset(cfg.explain_preset), progress=True)
    if cfg.irl_iterations is not None:
        ecfg = dataclasses.replace(ecfg, irl=ecfg.irl.with_iterations(cfg.irl_iterations))
    if cfg.irl_objective is not None:
        ecfg = dataclasses.replace(ecfg, irl=dataclasses.replace(ecfg.irl,
                                                                 objective=cfg.irl_objective))
    if cfg.misleading_pair_batch is not None:
        ecfg = dataclasses.replace(ecfg, misleading=dataclasses.replace(
            ecfg.misleading, pair_batch=int(cfg.misleading_pair_batch)))
    return ecfg


def _explain_all(env, cfg: PipelineConfig, run_dir: Path, ts, agent, *, seed: int, seeds: int,
                 log) -> list:
    """The explanation of every seed's agent (loaded when already on disk). The agent is a black
    box: only its policy's actions (``cfg.demo_policy``) on the demonstrations are used. ``ts``
    None (a run from a bundle, no agent state): a missing explanation is made again from the
    agent's actors that the bundle carried (``portable.ACTORS``), and must be on disk where it
    carried none. The stage's log lines (one per part, one per tenth of ML-IRL) print with or
    without progress bars: they are what a device call's log keeps of a stage it cut short."""
    from utility_jax.agents.algos import actor_params, policy_fn
    from utility_jax.explain import load_explanation, run_explanation_batched

    if cfg.demo_policy not in DEMO_POLICIES:
        raise ValueError(f"unknown demo policy {cfg.demo_policy!r}; choose one of "
                         f"{', '.join(DEMO_POLICIES)}")
    ecfg = explain_config(cfg)
    outs = [run_dir / "explain" / f"seed{seed + i}" for i in range(seeds)]
    explanations: list = [None] * seeds
    for i, out in enumerate(outs):
        try:
            explanations[i] = load_explanation(out, env, ecfg)
            log(f"[utility_jax] explain seed {seed + i}: loaded from {out}")
        except Exception:  # noqa: BLE001 - missing or partial: explain it again below
            pass
    todo = [i for i in range(seeds) if explanations[i] is None]
    actors = None
    if todo and ts is not None:
        actors = jax.vmap(lambda t: actor_params(agent, t))(ts)
    elif todo:  # a run from a bundle: the agent's actors, where its bundle carried them
        from utility_jax.portable import load_actors

        actors = load_actors(run_dir, agent, seed, seeds)
    if todo and actors is None:
        from utility_jax.errors import RunDirError

        raise RunDirError(f"the explanation of seed(s) {[seed + i for i in todo]} under "
                          f"{run_dir}/explain is missing or unreadable, and this run has no agent "
                          "state or actors to explain again with (it was started from a bundle "
                          "exported before session 55): start a new run from the bundle")
    if todo:
        act = policy_fn(agent, deterministic=cfg.demo_policy == "deterministic")
        log(f"[utility_jax] explain seed(s) {[seed + i for i in todo]} (vmapped): demonstrations "
            f"({cfg.demo_policy} agent policy), ML-IRL, Monte-Carlo Q, misleading pairs, cost")
        sel = actors if len(todo) == seeds else jax.tree_util.tree_map(
            lambda x: x[jnp.asarray(todo)], actors)
        keys = jnp.stack([jax.random.PRNGKey(20_000 + seed + i) for i in todo])
        new = run_explanation_batched(env, act, sel, ecfg, [outs[i] for i in todo], keys,
                                      explain_hparams(cfg))
        for i, ex in zip(todo, new, strict=True):
            explanations[i] = ex
    return explanations


def _rice_constraint_context(env, cfg: PipelineConfig, run_dir: Path, ts, agent: SAC,
                             explanations: list, *, seed: int, seeds: int, log):
    """(ImproveContext with RICE's cost, budgets[S]) for ``rice-constraint``; cached on disk."""
    from utility_jax.baselines import method_config
    from utility_jax.baselines.rice_constraint import rice_cost
    from utility_jax.checkpoint import (
        latest_checkpoint,
        read_meta,
        restore_checkpoint,
        save_checkpoint,
    )
    from utility_jax.explain import explain_preset

    ecfg = explain_preset(cfg.explain_preset)
    rcfg = method_config("rice", cfg.method_preset)
    nets = explanations[0].sac_nets
    by_pi_hat = cfg.budget_reference == "pi_hat"
    fn = jax.jit(jax.vmap(lambda a, k, ph: rice_cost(
        env, agent.nets, a, k, num_demos=ecfg.num_demos, discount=ecfg.mc.discount,
        rice_cfg=rcfg, cost_cfg=ecfg.cost,
        ref_policy=(lambda o, kk: policy_sample(nets, ph, o, kk)[0]) if by_pi_hat else None)[:2]))
    pi_hats = _stack([e.actor_params for e in explanations])
    keys = jnp.stack([jax.random.PRNGKey(30_000 + seed + i) for i in range(seeds)])
    d = run_dir / method_dir("rice-constraint") / "rice_cost"
    path = latest_checkpoint(d)
    if path is not None and read_meta(path).get("budget_reference", "demos") != cfg.budget_reference:
        path = None  # cached for the other budget reference: recompute
    if path is not None:
        cost, jc = restore_checkpoint(path, jax.eval_shape(fn, ts.params.actor, keys, pi_hats))
        log(f"[utility_jax] rice-constraint: RICE's critical-state cost loaded from {d}")
    else:
        log("[utility_jax] rice-constraint: RICE mask network and critical states of the agent")
        cost, jc = jax.block_until_ready(fn(ts.params.actor, keys, pi_hats))
        save_checkpoint(d, 0, (cost, jc), {"seeds": seeds, "seed": seed,
                                           "budget_reference": cfg.budget_reference}, keep=1)
    ctx = _stack([ImproveContext.from_explanation(e, _index(cost, i))
                  for i, e in enumerate(explanations)])
    return ctx, cfg.budget_fraction * np.asarray(jax.device_get(jc))


def _run_baseline(env, cfg: PipelineConfig, ccfg: Any, method: str, ts, out_dir: Path, *,
                  seed: int, seeds: int, checkpoint_every: int, progress: bool, log,
                  mesh=None) -> dict:
    """Run (or resume) a baseline that fine-tunes the agent's whole state (RICE, SIL, LIR) with
    the agent's own algorithm (``ccfg``, the "<agent> continued" config, selects it: SAC, TD3 or
    PPO), for the same env steps and with the same evaluation as "<agent> continued". Returns
    `run_chunks`' timing."""
    from utility_jax.baselines import BudgetConfig, make_improver, method_config

    budget = BudgetConfig(env_steps=ccfg.num_chunks * ccfg.steps_per_env_chunk, sac=ccfg)
    name = BASELINES[method]
    imp = make_improver(name, env, budget, method_config(name, cfg.method_preset, budget.algo))
    mhp = imp.default_hparams()
    log(f"[utility_jax] {METHOD_LABELS[method]}: {budget.env_steps} env steps from the "
        f"{budget.algo.upper()} agent's whole state, fine-tuning with {budget.algo.upper()}")
    init = jax.jit(jax.vmap(lambda k, h, a: imp.init(a, k, h, mhp)[0]))
    chunk = jax.jit(jax.vmap(lambda st, h: imp.chunk(st, h, mhp)), donate_argnums=(0,))
    return run_chunks(init, lambda st, h, a: chunk(st, h), budget.num_chunks, out_dir, seed=seed,
                      seeds=seeds, hps=sweep_hparams(imp.agent_hparams(), seeds), context=ts,
                      checkpoint_every=checkpoint_every, progress=progress,
                      desc=METHOD_LABELS[method], mesh=mesh)[2]


def agent_final_alpha(agent_records: list[dict], seed: int, seeds: int) -> np.ndarray:
    """[seeds] entropy temperature of the SAC agent of each seed ``seed .. seed + seeds - 1`` in
    its last recorded chunk (the agent's ``metrics.jsonl`` rows). Raises ValueError when a seed
    has no ``alpha`` record (an agent of another algorithm, or no agent chunk yet)."""
    last = max((r["chunk"] for r in agent_records), default=None)
    alpha = {r["seed"]: r["alpha"] for r in agent_records if r["chunk"] == last and "alpha" in r}
    wanted = range(seed, seed + seeds)
    missing = [s for s in wanted if s not in alpha]
    if missing:
        raise ValueError(f"improve_init_alpha='agent': no recorded agent temperature for seed(s) "
                         f"{missing} (only a SAC agent's metrics.jsonl has one); give a number")
    return np.array([alpha[s] for s in wanted], np.float32)


def improve_hparams(cfg: PipelineConfig, budgets, seeds: int,
                    agent_alpha: Any = None) -> ImproveHParams:
    """The improvement's hyperparameters, one row per seed: ImproveHParams's defaults, the
    per-seed cost budgets ``budgets`` ([seeds] or a scalar), ``cfg.theta_lr`` and
    ``cfg.improve_init_alpha`` when set; for ``improve_init_alpha="agent"`` the inner SAC of
    each seed starts at ``agent_alpha`` ([seeds], `agent_final_alpha`)."""
    hp = ImproveHParams()
    if cfg.theta_lr is not None:
        hp = hp._replace(theta_lr=cfg.theta_lr)
    if cfg.improve_init_alpha == "agent":
        if agent_alpha is None:
            raise ValueError("improve_init_alpha='agent' needs the agents' temperatures "
                             "(agent_alpha)")
        hp = hp._replace(sac=hp.sac._replace(init_alpha=np.asarray(agent_alpha, np.float32)))
    elif cfg.improve_init_alpha is not None:
        hp = hp._replace(sac=hp.sac._replace(init_alpha=cfg.improve_init_alpha))
    hps = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(jnp.asarray(x, jnp.float32),
                                                            (seeds,)), hp)
    return hps._replace(budget=jnp.broadcast_to(jnp.asarray(budgets, jnp.float32), (seeds,)))


def run_after_agent(env, cfg: PipelineConfig, run_dir: Path, ts, *, seed: int, seeds: int,
                    progress: bool = True, checkpoint_every: int = 1, log=print,
                    mesh=None) -> dict:
    """Run (or resume) the stages after the agent, given the agent's batched final state `ts`
    (None for a run from a bundle, whose methods need only the saved explanations):
    the explanation (when a method needs it), then each of ``cfg.methods`` in turn, then the
    report data. With a ``mesh`` the seed axis of every vmapped stage is sharded over its
    devices. Returns {"summary": ..., "figures": [...]} for report.md / report.json.
    """
    from utility_jax.explain.cost import cost_fn
    from utility_jax.explain.irl import scaled_reward_fn

    run_dir = Path(run_dir)
    methods = check_methods(cfg.methods, cfg.agent_algo)
    walls: dict[str, float] = {}
    from utility_jax.agents.algos import default_hparams, make_agent

    agent = make_agent(cfg.agent_algo, env, cfg.agent)
    a_label = agent_label(cfg.agent_algo)
    agent_records = read_jsonl(run_dir / "agent" / "metrics.jsonl")
    explanations: list = []
    budgets = np.zeros(seeds)
    if any(m in UTILITY_VARIANTS for m in methods):
        t = time.perf_counter()
        explanations = _explain_all(env, cfg, run_dir, ts, agent, seed=seed, seeds=seeds, log=log)
        walls["explain"] = time.perf_counter() - t
        budgets = cfg.budget_fraction * np.array([reference_cost_return(e, cfg.budget_reference)
                                                  for e in explanations])

    ex0 = explanations[0] if explanations else None
    agent_alpha = (agent_final_alpha(agent_records, seed, seeds)
                   if cfg.improve_init_alpha == "agent" else None)

    r_hat_apply = scaled_reward_fn(ex0.reward_net) if ex0 is not None else None

    ccfg = continued_config(cfg.agent, cfg.improve)
    records: dict[str, list[dict]] = {}
    method_budgets: dict[str, list[float]] = {}
    improvers: dict[str, Any] = {}
    timings: dict[str, dict] = {}
    for method in methods:
        out_dir = run_dir / method_dir(method)
        label = method_label(method, cfg.agent_algo)
        t = time.perf_counter()
        if method in UTILITY_VARIANTS:
            icfg = dataclasses.replace(cfg.improve, variant=UTILITY_VARIANTS[method])
            improver = Improver(icfg, env, r_hat_apply, cost_fn)
            improvers[method] = improver
            if method == "rice-constraint":
                ctx, b = _rice_constraint_context(env, cfg, run_dir, ts, agent, explanations,
                                                  seed=seed, seeds=seeds, log=log)
            else:
                ctx = _stack([ImproveContext.from_explanation(e) for e in explanations])
                b = budgets
            hps = improve_hparams(cfg, b, seeds, agent_alpha)
            method_budgets[method] = np.asarray(b).tolist()
            log(f"[utility_jax] {label} (variant {icfg.variant}): {icfg.sac.total_env_steps} env "
                f"steps from pi_hat" + (f", budget b = {np.round(b, 4).tolist()}"
                                        if icfg.constrained else "")
                + (f", theta_lr {float(hps.theta_lr[0]):g}" if icfg.shaped else "")
                + (f", {icfg.critic_warmup_updates} critic warm-up updates"
                   if icfg.critic_warmup_updates else "")
                + (f", hypergradient baseline {icfg.hypergradient_baseline}"
                   if icfg.hypergradient_baseline and icfg.shaped else "")
                + (f", inner temperature from "
                   f"{[round(float(a), 4) for a in hps.sac.init_alpha]}"
                   if cfg.improve_init_alpha is not None else ""))
            timings[method] = run_chunks(
                jax.jit(jax.vmap(improver.init)),
                jax.jit(jax.vmap(improver.chunk), donate_argnums=(0,)),
                icfg.num_chunks, out_dir, seed=seed, seeds=seeds, hps=hps, context=ctx,
                checkpoint_every=checkpoint_every, progress=progress, desc=label, mesh=mesh)[2]
        elif method == "sac":
            cont = make_agent(cfg.agent_algo, env, ccfg)
            log(f"[utility_jax] {label}: {ccfg.num_chunks * ccfg.steps_per_env_chunk} env steps "
                "from the agent's whole state")
            # Starts from the agent's whole state (networks, temperature, optimisers, buffer, envs).
            timings[method] = run_chunks(
                lambda k, h, c: jax.tree_util.tree_map(jnp.copy, ts),
                jax.jit(jax.vmap(lambda s, h, c, cont=cont: cont.chunk(s, h, None),
                                 in_axes=(0, 0, None)), donate_argnums=(0,)),
                ccfg.num_chunks, out_dir, seed=seed, seeds=seeds,
                hps=sweep_hparams(default_hparams(cont), seeds), context=None,
                checkpoint_every=checkpoint_every, progress=progress, desc=label, mesh=mesh)[2]
        else:
            timings[method] = _run_baseline(env, cfg, ccfg, method, ts, out_dir, seed=seed,
                                            seeds=seeds, checkpoint_every=checkpoint_every,
                                            progress=progress, log=log, mesh=mesh)
        walls[method] = time.perf_counter() - t
        records[label] = read_jsonl(out_dir / "metrics.jsonl")
        for r in records[label]:
            if method in method_budgets:
                r["budget"] = float(method_budgets[method][r["seed"] - seed])

    # ---- report ------------------------------------------------------------------------------
    from utility_jax.report.pipeline_report import plot_dual, plot_returns, plot_shaping

    # SAC continued counts env steps on from the agent's; every other method counts its own from
    # 0 and is placed after the agent's steps (the explanation's own env steps are reported, not
    # drawn).
    agent_steps = float(cfg.agent.total_env_steps)
    offsets = {method_label(m, cfg.agent_algo): agent_steps for m in methods if m != "sac"}
    plot_returns(run_dir / "returns.png", {a_label: agent_records, **records}, offsets=offsets)
    figures = ["returns.png"]
    constrained = [m for m in methods if m in UTILITY_VARIANTS and improvers[m].cfg.constrained]
    if constrained:
        plot_dual(run_dir / "dual.png", records[METHOD_LABELS[constrained[0]]])
        figures.append("dual.png")
    shaped = [m for m in methods if m in UTILITY_VARIANTS and improvers[m].cfg.shaped]
    if shaped:  # r vs r_theta on the first demonstration of seed 0
        m0 = shaped[0]
        try:
            from utility_jax.checkpoint import latest_checkpoint, restore_checkpoint
            from utility_jax.explain.demos import collect_demos

            imp0 = improvers[m0]
            ctx0 = _stack([ImproveContext.from_explanation(e) for e in explanations])
            hps0 = improve_hparams(cfg, 0.0, seeds)  # for the state's shapes only
            from utility_jax.sharding import placed_like

            tmpl = placed_like(jax.eval_shape(jax.vmap(imp0.init), seed_keys(seed, seeds), hps0,
                                              ctx0), None)
            st = restore_checkpoint(latest_checkpoint(run_dir / method_dir(m0) / "checkpoints"),
                                    tmpl)
            pol = ex0.pi_hat(deterministic=True)
            d = jax.jit(lambda k: collect_demos(env, pol, k, 1))(jax.random.PRNGKey(7))
            obs, act, r = d.obs[0], d.action[0], d.reward[0]
            rh = r_hat_apply((ex0.reward_params, ex0.reward_scale), obs, act)
            rt = imp0.shaped_reward(_index(st.theta, 0), r, rh)
            plot_shaping(run_dir / "shaping.png", np.asarray(r), np.asarray(rh), np.asarray(rt),
                         f"one pi_hat trajectory: r, r_hat and {METHOD_LABELS[m0]}'s learned "
                         "shaping reward (seed 0)")
            figures.append("shaping.png")
        except Exception as e:  # noqa: BLE001 - a missing picture must not lose the run's numbers
            log(f"[utility_jax] shaping plot skipped: {e!r}")
    for name in ("rewards.png", "misleading.png", "trajectories.png", "irl_curve.png"):
        if (run_dir / "explain" / f"seed{seed}" / name).exists():
            figures.append(f"explain/seed{seed}/{name}")
    ex_per_seed = per_seed_metrics([e.metrics for e in explanations])
    finals = {a_label: _final(agent_records, seeds)}
    finals.update({label: _final(recs, seeds) for label, recs in records.items()})
    per_seed = {a_label: _per_seed(agent_records, seeds)}
    per_seed.update({label: _per_seed(recs, seeds) for label, recs in records.items()})
    summary = {
        "methods": list(methods),
        "agent_algo": cfg.agent_algo,
        "agent_label": a_label,
        "method_labels": {m: method_label(m, cfg.agent_algo) for m in methods},
        "final_returns": finals,
        "final_returns_per_seed": per_seed,
        "improve_env_steps": cfg.improve.sac.total_env_steps,
        "baseline_env_steps": ccfg.num_chunks * ccfg.steps_per_env_chunk,
        "budgets": budgets.tolist(),
        "method_budgets": method_budgets,
        "demo_policy": cfg.demo_policy,
        "explanation": {k: v[0] for k, v in ex_per_seed.items()},  # seed 0's
        # Every seed's numbers: UTILITY's variants start from each seed's own pi_hat.
        "explanation_per_seed": ex_per_seed,
        "stage_wall_s": {k: round(v, 1) for k, v in walls.items()},
        "curves": {label: _improvement_curve(recs, agent_steps if label == method_label(
            "sac", cfg.agent_algo) else 0.0) for label, recs in records.items()},
    }
    if "sac" in walls:
        summary["wall_ratio_vs_sac_continued"] = {
            method_label(m, cfg.agent_algo): walls[m] / max(walls["sac"], 1e-9)
            for m in methods if m != "sac"}
        if "utility" in walls:
            summary["improve_over_continued_wall_ratio"] = walls["utility"] / max(walls["sac"], 1e-9)
    steady = {m: steady_chunk_timing(t, records[method_label(m, cfg.agent_algo)])
              for m, t in timings.items()}
    summary["stage_timing"] = {m: {**timings[m], **(steady[m] or {})} for m in timings}
    per = (steady.get("sac") or {}).get("steady_s_per_env_step")
    if per:
        summary["steady_wall_ratio_vs_sac_continued"] = {
            method_label(m, cfg.agent_algo): v["steady_s_per_env_step"] / per
            for m, v in steady.items() if v and v["steady_s_per_env_step"] and m != "sac"}
    return {"summary": summary, "figures": figures}


def steady_chunk_timing(timing: dict, records: list[dict]) -> dict | None:
    """Seconds per chunk and per env step of a stage's chunks after its first (which includes
    the chunk's compilation), from `run_chunks`' timing and the stage's metrics records; None
    when fewer than two chunks ran in this process (e.g. a resumed stage with one left).

    The ratio of two methods' `steady_s_per_env_step` is their cost for the same env steps with
    compilation taken out; checkpoint saves are included, as in the stage's wall. Where the timing
    has `save_s` (the saves' total), the chunks after the first are timed without any save
    (`steady_compute_s`, per chunk), and the saves are added back as their mean per chunk
    (`save_s_per_chunk`); older timings (no `save_s`) count every save in the later chunks."""
    n = timing.get("chunks_run", 0)
    if n < 2 or timing.get("first_chunk_s") is None:
        return None
    chunks = sorted({r["chunk"] for r in records})[-n:]
    steps = {r["chunk"]: r["env_steps"] for r in records}
    per_chunk_steps = (steps[chunks[-1]] - steps[chunks[0]]) / (n - 1)
    out = {}
    if timing.get("save_s") is not None:
        compute = (timing["loop_s"] - timing["first_chunk_s"] - timing["save_s"]) / (n - 1)
        out = {"steady_compute_s": compute, "save_s_per_chunk": timing["save_s"] / n}
        s = compute + timing["save_s"] / n
    else:
        s = (timing["loop_s"] - timing["first_chunk_s"]) / (n - 1)
    return {"steady_chunk_s": s, "env_steps_per_chunk": per_chunk_steps,
            "steady_s_per_env_step": s / per_chunk_steps if per_chunk_steps > 0 else None, **out}
