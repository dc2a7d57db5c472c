"""``python -m utility_jax.run --task ant``: the staged end-to-end UTILITY job.

Stages (each writes into the run directory and is resumed or skipped when already done):
  agent      train the (non-optimal) base agent on the delayed task (vmapped seeds): SAC, or
             PPO / TD3 with --agent-algo
  evaluate   deterministic ground-truth evaluation of the agent
  explain    per seed: demonstrations of the black-box agent, ML-IRL r_hat / pi_hat, Monte-Carlo
             Q of pi_hat, misleading pairs C, cost c (utility_jax.explain)
  methods    each of --methods in turn, same improvement budget and evaluation (vmapped seeds):
             utility (UTILITY's constrained bi-level triple loop from pi_hat), sac (the control:
             plain SAC continued from the agent), rice, sil, lir, and the ablations shaping-only,
             constraint-only, shaping-no-diff, rice-constraint
  report     report.md / report.json / PNG plots
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import sys
import time
from pathlib import Path
from typing import Literal, Optional, Union

import numpy as np
import tyro

Method = Literal["sac", "utility", "rice", "sil", "lir", "shaping-only", "constraint-only",
                 "shaping-no-diff", "rice-constraint"]


@dataclasses.dataclass
class RunArgs:
    """Run the UTILITY pipeline on a delayed-reward MJX task."""

    task: str = "ant"
    """Brax task name (ant, halfcheetah, hopper, walker2d, humanoid, ...)."""
    delay: int = 20
    """Reward delay in steps (0: dense reward)."""
    episode_length: int = 100
    """Episode length T (time-limit truncation)."""
    preset: Literal["auto", "cpu", "gpu", "tiny"] = "auto"
    """Budget preset; auto picks gpu when JAX sees a GPU, else cpu."""
    agent_algo: Literal["sac", "ppo", "td3"] = "sac"
    """Algorithm of the base agent that is explained and improved (rice, sil and lir fine-tune it
    with this same algorithm; rice-constraint needs a SAC agent)."""
    seeds: int = 1
    """Number of seeds, vmapped in one compiled program."""
    seed: int = 0
    """First seed; seed i of the sweep uses PRNGKey(seed + i)."""
    devices: Optional[int] = None
    """Local devices to shard the seed axis over (default: the most that divide --seeds)."""
    total_env_steps: Optional[int] = None
    """Override the preset's agent budget in env steps (random warm-up included)."""
    num_envs: Optional[int] = None
    """Override the preset's number of parallel envs."""
    grad_updates_per_step: Optional[int] = None
    """Override the preset's gradient updates per vector env step (SAC, TD3)."""
    steps_per_chunk: Optional[int] = None
    """Override the preset's train steps per jitted chunk (one eval/checkpoint per chunk; SAC,
    TD3)."""
    improve_chunks: Optional[int] = None
    """Override the preset's improvement budget as a number of chunks (each chunk is the same
    number of env steps for every method, with one evaluation after it)."""
    out: Path = Path("runs")
    """Parent folder of new run directories."""
    name: Optional[str] = None
    """Run directory name (default: <task>-<preset>-<timestamp>)."""
    resume: Optional[Path] = None
    """Continue the interrupted run in this directory from its last finished chunk."""
    from_bundle: Optional[Path] = None
    """Start a new run from the bundle of an explained run (``python -m utility_jax.portable
    export``): its task, seeds, preset, agent records and explanations are the bundle's, the agent
    and explanation stages are not run, and only methods that start from pi_hat can run (utility,
    shaping-only, constraint-only, shaping-no-diff). Kept by --resume."""
    checkpoint_every: int = 1
    """Checkpoint every this many chunks (always after the last one)."""
    stop_after_chunks: Optional[int] = None
    """Stop after this many agent chunks in total (to test interruption and --resume)."""
    deterministic: bool = False
    """Deterministic GPU kernels and highest matmul precision (slower)."""
    progress: bool = True
    """Show progress bars (the stages' log lines, the explanation's included, print either
    way)."""
    methods: tuple[Method, ...] = ("utility", "sac")
    """Improvement methods, run one after the other with the same budget: utility, sac (the agent's
    own algorithm continued), rice, sil, lir (for SAC, TD3 and PPO agents, fine-tuning with the
    agent's algorithm); ablations (paper Tables 2-3) shaping-only, constraint-only,
    shaping-no-diff, rice-constraint (SAC agents only)."""
    budget_fraction: float = 0.5
    """Cost budget b as a fraction of J_c of --budget-reference."""
    budget_reference: Literal["pi_hat", "demos"] = "pi_hat"
    """Whose J_c the budget is a fraction of: pi_hat (the stochastic imitation policy the
    improvement starts from, on fresh episodes) or demos (the agent's demonstrations)."""
    theta_lr: Optional[float] = None
    """Adam step of UTILITY's outer ascent on theta, the shaping reward's parameters (utility,
    shaping-only, shaping-no-diff; default ImproveHParams.theta_lr, 1e-3). 0 freezes the shaping
    at r_theta = r. Kept by --resume."""
    critic_warmup_updates: Optional[int] = None
    """Critic-only updates (SAC critic, Q_r, Q_c; actor frozen at pi_hat) after the improvement
    stage's pi_hat warm-up collection, before its first actor update (UTILITY and its variants;
    default ImproveConfig.critic_warmup_updates, 0). Kept by --resume."""
    hypergradient_baseline: Optional[Literal["mean"]] = None
    """What is subtracted from the weights of UTILITY's surrogate hypergradient (default None:
    nothing, the paper's estimator; "mean": their batch mean, so that the outer step never
    shifts r_theta by a constant everywhere: docs/improve.md, "The constant shift"). A probe,
    not the paper's method. Kept by --resume."""
    improve_init_alpha: Optional[Union[float, Literal["agent"]]] = None
    """Entropy temperature the inner SAC of UTILITY and its variants starts from, then learns as
    usual (default SACHParams.init_alpha, 1.0: pi_hat's own temperature in ML-IRL); "agent":
    each seed's SAC agent's temperature after its last chunk (SAC agents only). Kept by
    --resume."""
    demo_policy: Literal["deterministic", "stochastic"] = "deterministic"
    """Which policy of the agent is demonstrated to the explanation: deterministic (the one whose
    return is reported as the agent's) or stochastic (its sampled actions, as in training)."""
    irl_iterations: Optional[int] = None
    """ML-IRL iterations of the explanation stage (default: the preset's, 40 for gpu). Each adds
    the inner SAC's steps_per_chunk vector steps (3,200 env steps and 200 updates for gpu), so
    this is pi_hat's RL budget (docs/explain.md, "Budget"). Kept by --resume and a run from a
    bundle (the explanation was made with it)."""
    irl_objective: Optional[Literal["step", "episode"]] = None
    """Normalisation of ML-IRL's reward objective (default "step": per-step means, the ML-IRL
    reference code's; "episode": per-episode sums over T, the likelihood's gradient where episodes
    terminate, which keeps r_hat's level from making pi_hat fall; docs/explain.md,
    "Terminations"). Kept by --resume and a run from a bundle (the explanation was made with
    it)."""
    irl_reward_lr: Optional[float] = None
    """Adam step of ML-IRL's reward network (default IRLHParams.reward_lr, 1e-3; the ML-IRL
    reference code's MuJoCo configs use 1e-4). The reward objective J = mean_D r_hat - mean_pi
    r_hat grows with it where pi_hat cannot catch up with D, and pi_hat falls once r_hat on its
    states plus the entropy bonus is negative (docs/explain.md, "Terminations"). Kept by --resume
    and a run from a bundle (the explanation was made with it)."""
    irl_reward_init_scale: Optional[float] = None
    """Factor on the initial output-layer weights of ML-IRL's reward network (default
    IRLHParams.reward_init_scale, 1: flax's init; 0: r_hat = 0 at the start, so the random init
    ranks no pair above D's: docs/explain.md, "Terminations"). Kept by --resume and a run from a
    bundle (the explanation was made with it)."""
    irl_alpha: Optional[float] = None
    """Fixed entropy temperature of ML-IRL's inner SAC, so of pi_hat (default
    IRLHParams.sac.init_alpha, 1: the likelihood of the soft-optimal policy at temperature 1;
    lower: a more deterministic pi_hat for the same r_hat). The improvement stage still starts
    at --improve-init-alpha's value: give both to start it at pi_hat's temperature. Kept by
    --resume and a run from a bundle (the explanation was made with it)."""
    misleading_pair_batch: Optional[int] = None
    """Demonstration pairs whose misleading levels are computed at once (default
    MisleadingConfig.pair_batch, 1024; 0: all at once). Changes memory, not values: at T = 1000
    all 10,000 pairs of 10 demonstrations at once need about 39 GiB for 5 seeds; lower it when
    the stage says the program "misleading" needs more device memory than is free."""
    stall_exit_s: float = 600.0
    """On the CPU backend: end the run (exit status 75, with the command that resumes it on one
    core) when the process uses under 2% of a core for this many seconds, XLA's CPU wedge
    (README, "If a CPU run stops making progress"); 0: never. Ignored on a GPU."""
    agent_only: bool = False
    """Run only the agent and evaluate stages. A resumed --agent-only run stays one unless
    --no-agent-only is given, which goes on to the explanation and improvement stages."""


IMPROVE_OPTIONS = ("theta_lr", "critic_warmup_updates", "improve_init_alpha",
                   "hypergradient_baseline")
"""The RunArgs fields that change UTILITY's improvement stage from its defaults (None: the
default): written to config.json, kept by --resume, recorded by experiments/paper_tables.py."""


def improve_config(preset: str, args: RunArgs):
    """The improvement stage's ImproveConfig: the preset's, with --improve-chunks,
    --critic-warmup-updates and --hypergradient-baseline applied where given; validated."""
    from utility_jax.presets import improve_preset

    icfg = improve_preset(preset)
    if args.improve_chunks is not None:
        per = icfg.sac.steps_per_chunk * icfg.env_steps_per_iteration
        icfg = dataclasses.replace(icfg, sac=dataclasses.replace(
            icfg.sac, total_env_steps=icfg.sac.learning_starts + args.improve_chunks * per))
    if args.critic_warmup_updates is not None:
        icfg = dataclasses.replace(icfg, critic_warmup_updates=args.critic_warmup_updates)
    if args.hypergradient_baseline is not None:
        icfg = dataclasses.replace(icfg, hypergradient_baseline=args.hypergradient_baseline)
    icfg.validate()
    return icfg


def _config_record(args: RunArgs, preset: str, cfg) -> dict:
    import jax

    return {
        "task": args.task, "delay": args.delay, "episode_length": args.episode_length,
        "preset": preset, "seeds": args.seeds, "seed": args.seed, "methods": list(args.methods),
        "agent_algo": args.agent_algo, "improve_chunks": args.improve_chunks,
        "budget_fraction": args.budget_fraction, "budget_reference": args.budget_reference,
        "demo_policy": args.demo_policy, "agent_only": args.agent_only,
        **{k: getattr(args, k) for k in (*ML_IRL_FIELDS, *IMPROVE_OPTIONS)},
        "agent": dataclasses.asdict(cfg),
        "versions": {"python": platform.python_version(), "jax": jax.__version__},
        "backend": jax.default_backend(),
        "devices": [str(d) for d in jax.devices()],
    }


def _shown(value) -> str:
    """A saved option's value for an error message (None is the default)."""
    return f"{value!r}" + (" (the default)" if value is None else "")


def _check_resume(run_dir: Path, args: RunArgs) -> dict:
    from utility_jax.errors import RunDirError

    cfg_path = run_dir / "config.json"
    if not cfg_path.is_file():
        raise RunDirError(f"{run_dir} is not a run directory (no config.json): pass the folder "
                          "that an earlier `python -m utility_jax.run` created")
    saved = json.loads(cfg_path.read_text())
    for field in ("task", "delay", "episode_length", *ML_IRL_FIELDS):
        if field in args._explicit and saved.get(field) != getattr(args, field):
            raise RunDirError(
                f"{run_dir} is a run of {field}={_shown(saved.get(field))}, not "
                f"{getattr(args, field)!r}: drop --{field.replace('_', '-')} to resume it, or "
                "start a new run")
    return saved


ML_IRL_FIELDS = ("irl_iterations", "irl_objective", "irl_reward_lr", "irl_reward_init_scale",
                 "irl_alpha")
"""The RunArgs fields that set ML-IRL (None: the preset's): kept by --resume, which refuses
another value (the explanations were made with them)."""
BUNDLE_FIELDS = ("task", "delay", "episode_length", "seeds", "seed", "agent_algo", "preset",
                 "demo_policy", *ML_IRL_FIELDS)
"""The RunArgs fields a run from a bundle takes from the bundle's run (they made its agent and
explanations); the improvement's options (methods, budget, chunks, IMPROVE_OPTIONS) are its own."""
EXPLAIN_FIELDS = ("demo_policy", *ML_IRL_FIELDS)
"""The `BUNDLE_FIELDS` that only the explanation uses: given with another value, a run from a
bundle that carries the agent's actors explains the agent again with them."""
AGENT_OVERRIDES = ("total_env_steps", "num_envs", "grad_updates_per_step", "steps_per_chunk")
"""The RunArgs fields that change the agent's budget (not given with --from-bundle)."""


def _read_bundle_or_exit(path: Path) -> dict:
    from utility_jax.portable import BundleError, read_bundle

    try:
        return read_bundle(path)
    except BundleError as e:
        raise SystemExit(str(e)) from None


def _adopt_bundle_config(args: RunArgs, meta: dict) -> bool:
    """Set the `BUNDLE_FIELDS` of ``args`` from the config of the bundle whose bundle.json is
    ``meta``; SystemExit when one given on the command line differs, or an agent budget option
    is given. Where the bundle carries the agent's actors (``portable.ACTORS``), the
    `EXPLAIN_FIELDS` given keep their values; returns whether one of them differs from the
    bundle's or the bundle is agent-only (``portable.explained``), i.e. whether the run explains
    the agent again instead of importing the explanations."""
    from utility_jax.portable import explained

    given = [k for k in AGENT_OVERRIDES if k in args._explicit]
    if given:
        raise SystemExit(f"--{given[0].replace('_', '-')} changes the agent, which a run from a "
                         "bundle does not train: drop it")
    saved, has_actors = meta["config"], bool(meta.get("agent_actors"))
    defaults = {"seed": 0, "agent_algo": "sac", "demo_policy": "stochastic"}
    explain_again = False
    for field in BUNDLE_FIELDS:
        value = saved.get(field, defaults.get(field))
        if field in args._explicit and getattr(args, field) != value:
            if field in EXPLAIN_FIELDS and has_actors:
                explain_again = True
                continue
            why = (" and its bundle has no agent actors to explain again with (exported before "
                   "session 55: export the run again, or start a new cell)"
                   if field in EXPLAIN_FIELDS else "")
            raise SystemExit(f"the bundle's run has {field}={_shown(value)}, not "
                             f"{getattr(args, field)!r}{why}: drop --{field.replace('_', '-')} "
                             "(a run from a bundle keeps the agent and explanations it was made "
                             "with)")
        setattr(args, field, value)
    return explain_again or not explained(meta)


def _read_evaluation(path: Path) -> dict | None:
    """The agent's evaluation.json of a finished agent stage, or None when it is missing or
    unreadable (e.g. cut mid-write), so that the caller evaluates the agent again."""
    try:
        ev = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    need = {"mean", "std", "per_seed_eval_return", "per_seed_eval_length", "zero_action"}
    need_zero = {"mean", "per_seed_eval_return", "per_seed_eval_length"}
    ok = (isinstance(ev, dict) and need <= ev.keys() and isinstance(ev["zero_action"], dict)
          and need_zero <= ev["zero_action"].keys())
    return ev if ok else None


_WATCHES: list = []
"""The stall watchdogs that main() started (stopped when it returns or raises)."""


def main(argv: list[str] | None = None) -> Path:
    """Parse the command line, run the implemented stages, and return the run directory."""
    try:
        return _main(argv)
    finally:
        # An in-process caller (the tests, a notebook) goes on without the run's watchdog.
        while _WATCHES:
            _WATCHES.pop().stop()


def _main(argv: list[str] | None) -> Path:
    argv = sys.argv[1:] if argv is None else argv
    args = tyro.cli(RunArgs, args=argv)
    args._explicit = {a.lstrip("-").split("=")[0].replace("-", "_") for a in argv
                      if a.startswith("--")}
    if args.deterministic:
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "")
                                   + " --xla_gpu_deterministic_ops=true").strip()
        os.environ["JAX_DEFAULT_MATMUL_PRECISION"] = "highest"

    import jax

    from utility_jax.agents.algos import (
        actor_params,
        make_agent,
        run_agent,
        saved_agent_config,
        zero_action_actor,
    )
    from utility_jax.envs import make_env
    from utility_jax.errors import RunDirError
    from utility_jax.pipeline import check_methods
    from utility_jax.presets import agent_preset, resolve_preset
    from utility_jax.report.metrics import write_json
    from utility_jax.report.stats import mean_std

    bundle = None  # (path, bundle.json) of a run started from a bundle (utility_jax.portable)
    if args.from_bundle is not None:
        if args.resume is not None:
            raise SystemExit("--from-bundle starts a new run and --resume continues one: give "
                             "one of them (a run started from a bundle resumes with --resume)")
        bundle = (Path(args.from_bundle), _read_bundle_or_exit(Path(args.from_bundle)))
        explain_again = _adopt_bundle_config(args, bundle[1])
        preset = bundle[1]["config"]["preset"]
        cfg = saved_agent_config(args.agent_algo, bundle[1]["config"])
        run_dir = args.out / (args.name or f"{args.task}-{preset}-bundle-"
                                           f"{time.strftime('%Y%m%d-%H%M%S')}")
        if (run_dir / "config.json").exists():
            raise SystemExit(f"{run_dir} already holds a run: continue it with --resume "
                             f"{run_dir}, or choose another --name / --out")
    elif args.resume is not None:
        saved = _check_resume(Path(args.resume), args)
        for field in ("task", "delay", "episode_length", "seeds", "seed", "budget_fraction",
                      "budget_reference", "improve_chunks", *ML_IRL_FIELDS,
                      *IMPROVE_OPTIONS):
            if field in saved:
                setattr(args, field, saved[field])
        # Run directories from before --demo-policy demonstrated the stochastic policy.
        args.demo_policy = saved.get("demo_policy", "stochastic")
        # An --agent-only run resumes as one; --no-agent-only goes on to explain and improve.
        if "agent_only" not in args._explicit and "no_agent_only" not in args._explicit:
            args.agent_only = saved.get("agent_only", False)
        if "methods" not in args._explicit and "methods" in saved:
            args.methods = tuple(saved["methods"])
        args.agent_algo = saved.get("agent_algo", "sac")
        if saved.get("from_bundle"):
            bundle = (Path(saved["from_bundle"]["file"]), saved["from_bundle"])
        preset = saved["preset"]
        cfg = saved_agent_config(args.agent_algo, saved)
        run_dir = Path(args.resume)
    else:
        preset = resolve_preset(args.preset)
        over = {k: getattr(args, k) for k in ("total_env_steps", "num_envs",
                                              "grad_updates_per_step", "steps_per_chunk")
                if getattr(args, k) is not None}
        cfg = agent_preset(args.agent_algo, preset)
        bad = [k for k in over if not hasattr(cfg, k)]
        if bad:
            raise SystemExit(f"--{bad[0].replace('_', '-')} does not apply to a "
                             f"{args.agent_algo.upper()} agent; drop it")
        cfg = dataclasses.replace(cfg, **over)
        run_dir = args.out / (args.name or f"{args.task}-{preset}-{time.strftime('%Y%m%d-%H%M%S')}")
        if (run_dir / "config.json").exists():
            # Never start a second run over a finished or interrupted one (it would overwrite
            # its config and mix checkpoints of two configurations).
            raise SystemExit(f"{run_dir} already holds a run: continue it with --resume {run_dir}, "
                             "or choose another --name / --out")
    if args.seeds < 1:
        raise SystemExit("--seeds must be >= 1")
    if args.improve_chunks is not None and args.improve_chunks < 1:
        raise SystemExit("--improve-chunks must be >= 1")
    if args.irl_iterations is not None and args.irl_iterations < 1:
        raise SystemExit(f"--irl-iterations must be >= 1 (got {args.irl_iterations})")
    if args.irl_reward_lr is not None and not args.irl_reward_lr > 0:
        raise SystemExit(f"--irl-reward-lr must be > 0 (got {args.irl_reward_lr})")
    if args.irl_reward_init_scale is not None and not args.irl_reward_init_scale >= 0:
        raise SystemExit("--irl-reward-init-scale must be >= 0 (got "
                         f"{args.irl_reward_init_scale}); 0 starts r_hat at 0")
    if args.irl_alpha is not None and not args.irl_alpha > 0:
        raise SystemExit(f"--irl-alpha must be > 0 (got {args.irl_alpha})")
    if args.misleading_pair_batch is not None and args.misleading_pair_batch < 0:
        raise SystemExit("--misleading-pair-batch must be >= 0 (got "
                         f"{args.misleading_pair_batch}); 0 scores all pairs at once")
    if args.theta_lr is not None and not args.theta_lr >= 0:
        raise SystemExit(f"--theta-lr must be >= 0 (got {args.theta_lr}); 0 freezes the shaping")
    if args.critic_warmup_updates is not None and args.critic_warmup_updates < 0:
        raise SystemExit("--critic-warmup-updates must be >= 0 "
                         f"(got {args.critic_warmup_updates})")
    if args.improve_init_alpha == "agent":
        if args.agent_algo != "sac":
            raise SystemExit(f"--improve-init-alpha agent needs a SAC agent: a {args.agent_algo} "
                             "agent has no temperature to start from; give a number")
    elif args.improve_init_alpha is not None and not args.improve_init_alpha > 0:
        raise SystemExit(f"--improve-init-alpha must be > 0 (got {args.improve_init_alpha}): "
                         "the temperature is learned in log space")
    if not args.stall_exit_s >= 0:
        raise SystemExit(f"--stall-exit-s must be >= 0 (got {args.stall_exit_s}); 0 turns the "
                         "watchdog off")
    cfg.validate()
    if not args.agent_only:
        try:
            check_methods(args.methods, args.agent_algo)
        except ValueError as e:
            raise SystemExit(str(e)) from None
    if bundle is not None:
        from utility_jax.portable import FROM_PI_HAT

        need_agent = [m for m in args.methods if m not in FROM_PI_HAT]
        if args.agent_only or need_agent:
            raise SystemExit(
                f"a run from a bundle has no agent state (only its records and explanations), so "
                f"{'--agent-only' if args.agent_only else ', '.join(need_agent)} cannot run in "
                f"it: choose --methods among {', '.join(FROM_PI_HAT)}, or run the others where "
                "the agent was trained")
    from utility_jax.sharding import seed_mesh

    try:
        mesh = seed_mesh(args.devices, seeds=args.seeds)
    except ValueError as e:
        raise SystemExit(str(e)) from None
    n_dev = len(mesh.devices.flat)
    mesh = mesh if n_dev > 1 else None  # one device: the plain, unsharded programs
    env = make_env(args.task, delay=args.delay, episode_length=args.episode_length)

    print(f"[utility_jax] task={args.task} delay={args.delay} T={args.episode_length} "
          f"preset={preset} ({jax.default_backend()}: {jax.devices()[0].device_kind}) "
          f"seeds={args.seeds} on {n_dev} device(s) -> {run_dir}")
    if jax.default_backend() == "cpu" and args.stall_exit_s > 0:
        from utility_jax.stall_watch import watch_run

        _WATCHES.append(watch_run(run_dir, args.stall_exit_s))
    sizes = (f"G={cfg.grad_updates_per_step}, batch {cfg.batch_size}"
             if hasattr(cfg, "grad_updates_per_step") else
             f"unroll {cfg.unroll_length}, {cfg.num_minibatches} minibatches x "
             f"{cfg.update_epochs} epochs")
    print(f"[utility_jax] agent: {args.agent_algo.upper()} {cfg.total_env_steps} env steps, "
          f"{cfg.num_envs} envs, {sizes}, {cfg.num_chunks} chunks")
    run_dir.mkdir(parents=True, exist_ok=True)
    if args.resume is None and bundle is not None:
        from utility_jax.portable import BundleError, import_bundle

        record = {**_config_record(args, preset, cfg), "from_bundle": {
            "file": str(bundle[0]), "source": bundle[1]["source"],
            "paper_run_id": bundle[1]["paper_run_id"], "created": bundle[1]["created"],
            "explained_again": explain_again}}
        try:  # the explanations, then config.json, then the agent's records (evaluation last)
            import_bundle(bundle[0], run_dir, record, explanations=not explain_again)
        except BundleError as e:
            raise SystemExit(str(e)) from None
        what = ("the agent's records and actors; the agent stage is not run, the explanation "
                "stage runs again with this run's ML-IRL options" if explain_again else
                "the agent's records and explanations; no agent state, so the agent and "
                "explanation stages are not run")
        print(f"[utility_jax] from bundle {bundle[0]} (run {bundle[1]['source']}): {what}")
    elif args.resume is None:
        (run_dir / "config.json").write_text(json.dumps(_config_record(args, preset, cfg),
                                                        indent=1))

    # Stage: agent ------------------------------------------------------------------------
    agent = make_agent(args.agent_algo, env, cfg)
    t0 = time.perf_counter()
    if bundle is not None:  # the agent's records came with the bundle; its state did not
        ts, timing = None, None
    else:
        ts, _, timing = run_agent(agent, run_dir / "agent", seed=args.seed, seeds=args.seeds,
                                  checkpoint_every=args.checkpoint_every,
                                  stop_after_chunks=args.stop_after_chunks,
                                  progress=args.progress,
                                  desc=f"agent ({args.agent_algo}, {args.task})", mesh=mesh)
    t_agent = time.perf_counter() - t0
    if args.stop_after_chunks is not None and args.stop_after_chunks < cfg.num_chunks:
        print(f"[utility_jax] stopped after {args.stop_after_chunks} chunks; continue with "
              f"--resume {run_dir}")
        return run_dir

    # Stage: evaluate ---------------------------------------------------------------------
    ev_path = run_dir / "agent" / "evaluation.json"
    # Written once the agent stage finished: a resumed run reuses it (the same agent), so every
    # method's record carries the same yardsticks and the agent's own training timing, and the
    # evaluation (not bit-reproducible on a GPU) is not run again. Unreadable: evaluated again.
    evaluation = (_read_evaluation(ev_path) if args.resume is not None or bundle is not None
                  else None)
    if evaluation is None and bundle is not None:
        raise RunDirError(f"{ev_path} is missing or unreadable, and a run from a bundle cannot "
                          f"evaluate its agent (it has no agent state): start the run again "
                          f"from {bundle[0]}")
    if bundle is not None:
        t_agent = float(evaluation.get("agent_wall_s", 0.0))
        how = f"the bundle's, agent trained in {t_agent:.0f} s where the bundle was written"
    elif evaluation is not None:
        how = f"loaded from {ev_path}"
    else:
        keys = jax.random.split(jax.random.PRNGKey(10_000 + args.seed), args.seeds)
        evaluate = jax.jit(jax.vmap(agent.evaluate))
        actor = actor_params(agent, ts)
        ev = jax.device_get(evaluate(actor, keys))
        # The "do nothing" reference (a = 0 every step) on the same episodes, through the same
        # compiled program: an agent below it has learned something worse than standing still.
        ev0 = jax.device_get(evaluate(zero_action_actor(agent, actor), keys))
        # Sample std over seeds (ddof=1), as in the report's and the paper tables' cells.
        ev_mean, ev_std = mean_std(ev["eval_return"])
        evaluation = {"per_seed_eval_return": ev["eval_return"].tolist(),
                      "mean": ev_mean, "std": ev_std,
                      "per_seed_eval_length": ev["eval_length"].tolist(),
                      "zero_action": {"per_seed_eval_return": ev0["eval_return"].tolist(),
                                      "mean": float(ev0["eval_return"].mean()),
                                      "per_seed_eval_length": ev0["eval_length"].tolist()},
                      "episodes_per_seed": cfg.eval_episodes, "agent_wall_s": t_agent,
                      "timing": timing}
        write_json(ev_path, evaluation)
        how = f"{t_agent:.0f} s"
    print(f"[utility_jax] agent ground-truth return: {evaluation['mean']:.1f} ± "
          f"{evaluation['std']:.1f} over {args.seeds} seed(s) ({how}; evaluate stage, "
          f"{cfg.eval_episodes} fresh episodes per seed; the final table uses the last chunk's "
          "evaluation, as for every method)")
    print(f"[utility_jax] reference: the zero-action policy (a = 0) scores "
          f"{evaluation['zero_action']['mean']:.1f} on the same episodes (episode length "
          f"{np.mean(evaluation['zero_action']['per_seed_eval_length']):.0f}; the agent's "
          f"{np.mean(evaluation['per_seed_eval_length']):.0f})")

    if args.agent_only:
        summary = ["# utility_jax run", "", f"- task: {args.task} (delay {args.delay}, "
                   f"T={args.episode_length}), preset {preset}, seeds {args.seeds}",
                   f"- agent ({args.agent_algo.upper()}) ground-truth return: "
                   f"{evaluation['mean']:.2f} ± "
                   f"{evaluation['std']:.2f}",
                   f"- reference, the zero-action policy (a = 0): "
                   f"{evaluation['zero_action']['mean']:.2f}",
                   "- --agent-only: explain/improve not run", ""]
        (run_dir / "report.md").write_text("\n".join(summary))
        print(f"[utility_jax] wrote {run_dir}/report.md")
        return run_dir

    # Stages: explain -> methods -> report ----------------------------------------------
    from utility_jax.pipeline import PipelineConfig, run_after_agent
    from utility_jax.report.pipeline_report import write_report

    icfg = improve_config(preset, args)
    pcfg = PipelineConfig(agent=cfg, explain_preset=preset, improve=icfg,
                          budget_fraction=args.budget_fraction,
                          budget_reference=args.budget_reference,
                          methods=check_methods(args.methods, args.agent_algo),
                          agent_algo=args.agent_algo, method_preset=preset,
                          demo_policy=args.demo_policy, theta_lr=args.theta_lr,
                          improve_init_alpha=args.improve_init_alpha,
                          irl_iterations=args.irl_iterations,
                          irl_objective=args.irl_objective,
                          irl_reward_lr=args.irl_reward_lr,
                          irl_reward_init_scale=args.irl_reward_init_scale,
                          irl_alpha=args.irl_alpha,
                          misleading_pair_batch=args.misleading_pair_batch)
    out = run_after_agent(env, pcfg, run_dir, ts, seed=args.seed, seeds=args.seeds,
                          progress=args.progress, checkpoint_every=args.checkpoint_every,
                          mesh=mesh)
    summary = {"task": args.task, "delay": args.delay, "episode_length": args.episode_length,
               "preset": preset, "seeds": args.seeds, "device": jax.devices()[0].device_kind,
               **out["summary"]}
    summary["stage_wall_s"]["agent"] = round(t_agent, 1)
    if bundle is not None:
        summary["from_bundle"] = json.loads((run_dir / "config.json").read_text())["from_bundle"]
    zr = np.asarray(evaluation["zero_action"]["per_seed_eval_return"])
    summary["reference_returns"] = {"zero action (a = 0)": (
        float(zr.mean()), float(zr.std(ddof=1)) if zr.size > 1 else 0.0)}
    path = write_report(run_dir, summary, out["figures"])
    for name, (m, s) in summary["final_returns"].items():
        print(f"[utility_jax] {name}: {m:.2f} ± {s:.2f}")
    print(f"[utility_jax] wrote {path}")
    return run_dir


if __name__ == "__main__":
    main()
