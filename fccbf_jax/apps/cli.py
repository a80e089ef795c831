"""Command line: ``fccbf-jax reproduce`` (also ``python -m fccbf_jax``)."""

from __future__ import annotations

import argparse
import sys

import numpy as np


def _enable_x64(dtype: str):
    import jax

    jax.config.update("jax_enable_x64", dtype == "float64")


def _robot(args):
    """``"puma560"`` (the paper's arm and start) or the model that ``--robot``/``--tool`` name."""
    name = args.robot or "puma560"
    if name == "puma560" and args.tool is None:
        return "puma560"
    from ..robots.registry import load_robot

    return load_robot(name, args.tool)


def _refuse(exc) -> int:
    """A refused command: one line on stderr, exit status 2 (nothing was created)."""
    print(f"error: {exc}", file=sys.stderr)
    return 2


def _check_common(args):
    """The options several commands share that no spec object checks, each against its own range."""
    from ..validation import ValidationError

    sd = getattr(args, "singular_damping", None)
    if sd is not None and not (np.isfinite(sd) and sd >= 0):
        raise ValidationError(f"--singular-damping: accepted range is a finite number >= 0, got {sd}")
    if getattr(args, "params", None) is not None and str(args.params).strip() == "":
        raise ValidationError("--params: empty path; name a params file (as written by fccbf-tune)")


def _add_robot_args(p):
    p.add_argument("--robot", default=None, metavar="NAME|FILE.urdf",
                   help="puma560 (default), panda, ur3, ur5, ur10 (URDFs of the optional example-robot-data "
                        "package), or a URDF file; the start pose above the surface is found by inverse kinematics")
    p.add_argument("--tool", default=None, metavar="FRAME", help="tool link of the URDF (default: the arm's flange "
                                                                   "or TCP; required with a URDF file)")


def _cmd_reproduce(args) -> int:
    _enable_x64(args.dtype)
    import jax.numpy as jnp

    from ..files import OutputFolder
    from ..jaxc import caching_on
    from ..validation import ValidationError
    from .reproduce import format_table, reproduce
    from ..scenarios import paper_scenario

    scenarios = ("simulation", "experiment") if args.scenario == "all" else (args.scenario,)
    try:  # every option, the arm and its start pose checked before anything is computed or written
        if args.k_interval is not None:
            lo, hi = args.k_interval
            if not (np.isfinite(lo) and np.isfinite(hi) and 0 < lo <= hi):
                raise ValidationError(f"--k-interval: accepted is 0 < LOW <= HIGH (N/m), got {lo} {hi}")
            if args.barrier != "robust":
                raise ValidationError("--k-interval: only the robust barrier uses it (add --barrier robust)")
        robot = _robot(args)
        first = paper_scenario(scenarios[0], dtype=getattr(jnp, args.dtype), robot=robot)   # the start pose exists
        from .loop_options import loop_banner, loop_from_args

        loop = loop_from_args(args, first.robot)
        claim = OutputFolder(args.out, args.force)
    except (ValidationError, OSError) as exc:
        return _refuse(exc)
    if args.barrier == "paper" or args.k_interval is None:
        print("NOTE: the paper's set-up: the controller is told the TRUE stiffness and position of the surface"
              + ("" if args.barrier == "paper" else " (the robust barrier's interval is that one stiffness)")
              + "; surfaces it does not know: fccbf-jax montecarlo")
    with claim as out:
        for name in scenarios:
            sub = out if len(scenarios) == 1 else out / name
            print(f"[{name}] {getattr(robot, 'name', robot)}: rolling out 3 controllers x 2 metrics (3 s at 1 kHz, "
                  f"{args.barrier} barrier), writing {sub}")
            if loop is not None:
                print(loop_banner(loop, args.untold_delay))
            res = reproduce(name, sub, force=True, metric=args.metric, dtype=getattr(jnp, args.dtype),
                            barrier=args.barrier, interval=args.k_interval, robot=robot, loop=loop,
                            untold=args.untold_delay, store=caching_on(), built=first if name == scenarios[0] else None)
            print(format_table(res["all"]))
            print(f"wrote {res['out']}/summary.json, metrics.json and figures")
    return 0


def _cmd_mjx(args) -> int:
    _enable_x64("float64")
    from ..files import OutputFolder
    from ..validation import ValidationError

    try:   # the options, MuJoCo and the arm's URDF checked before anything is written
        if args.steps < 1:
            raise ValidationError(f"--steps: accepted range is >= 1, got {args.steps}")
        try:
            import mujoco  # noqa: F401
            from mujoco import mjx  # noqa: F401
        except ImportError as exc:
            raise ValidationError(f"mjx: needs MuJoCo MJX ({exc}); install it with pip install 'fccbf-jax[mjx]'") \
                from None
        arm = args.robot not in (None, "puma560") or args.tool is not None
        if arm:
            from .reproduce_mjx import check_mjx_arm

            checked = check_mjx_arm(args.robot or "puma560", args.tool)
        from .loop_options import loop_banner, loop_from_args, loop_options_given

        model = None    # the arm whose joints the loop's per-joint values must fit (the UR5e has the Puma's 6)
        if loop_options_given(args):
            from ..scenarios import paper_scenario

            model = checked[0] if arm else paper_scenario("simulation").robot
        loop = loop_from_args(args, model)
        claim = OutputFolder(args.out, args.force)
    except (ValidationError, OSError) as exc:
        return _refuse(exc)
    from .reproduce_mjx import run_mjx, run_mjx_arm

    if args.barrier == "paper":
        print("NOTE: the controllers are told the TRUE stiffness and position of each plant's surface (the paper's "
              "barrier); --barrier robust tells an interval")
    print(f"MJX plants, {args.steps} steps at 1 kHz, {args.barrier} barrier, writing {claim.path} "
          "(MJX on a CPU takes minutes)")
    if loop is not None:
        print(loop_banner(loop, args.untold_delay))
    with claim as out:
        if arm:
            run_mjx_arm(args.robot or "puma560", out, force=True, steps=args.steps, tool=args.tool, barrier=args.barrier,
                        loop=loop, untold=args.untold_delay)
        else:
            run_mjx(out, force=True, steps=args.steps, barrier=args.barrier, loop=loop, untold=args.untold_delay)
    print(f"wrote {out}/mjx_summary.json and mjx_forces.png")
    return 0


def _json_safe(x):
    """``NaN`` and ``+-inf`` become ``null`` (valid JSON for every reader; documented in docs/robust_overview.md)."""
    if isinstance(x, dict):
        return {k: _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    if isinstance(x, (float, np.floating)):
        return float(x) if np.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x


def spec_from_args(args, robot=None):
    """The :class:`~fccbf_jax.apps.montecarlo.MonteCarloSpec` of ``fccbf-jax montecarlo``'s options (one
    validation, errors naming the options)."""
    from .montecarlo import MonteCarloSpec

    saved = getattr(args, "saved_spec", None)
    if saved is not None:      # --from: the saved spec, with the runs of --n / --target-rate if given
        spec = MonteCarloSpec.from_dict(saved)
        return spec if args.n is None else spec.replace(n=args.n)
    belief = args.belief or ("mismatch" if args.mismatch > 0 else "fixed")
    from .loop_options import loop_from_args

    return MonteCarloSpec(loop=loop_from_args(args, robot),
        n=256 if args.n is None else args.n, seed=args.seed, steps=args.steps, k_low=args.k_low, k_high=args.k_high, k_dist=args.k_dist,
        contact=args.contact, surface_offset_std=args.surface_offset_std, tilt_std=args.tilt_std, slope=args.slope,
        slide_speed=args.slide_speed, noise=0.0 if args.noise is None else args.noise, bias=args.bias, belief=belief,
        model_stiffness=args.model_stiffness, mismatch=args.mismatch, belief_k_low=args.belief_k_low,
        belief_k_high=args.belief_k_high, belief_surface_offset=args.belief_surface_offset,
        law_exponent=args.law_exponent, reference=args.reference, reference_depth=args.reference_depth)


def truth_line(belief: str, exact_columns=()) -> str:
    """The first line of every output in which a controller is given the true stiffness ("" if none is)."""
    if belief == "exact":
        return "NOTE: every controller here is told the TRUE stiffness and position of each surface (--belief exact)"
    if exact_columns:
        return (f"NOTE: column(s) {', '.join(exact_columns)}: the controller is told the TRUE stiffness and position "
                "of each surface (a best case); the others are not")
    return ""


def _cmd_montecarlo(args) -> int:
    _enable_x64("float64")

    import jax.numpy as jnp

    from ..control.robust import default_contact_force, default_force_margin
    from ..files import DEFAULT_NEED_BYTES, OutputFolder
    from ..validation import (
        ValidationError,
        check_controller_params,
        check_observer_stability,
    )
    from .params_io import load_params
    from ..scenarios import CONTROLLERS, paper_scenario

    try:
        if args.from_file is not None:
            _options_from(args)
        if args.target_rate is not None:
            from .montecarlo import runs_for_rate

            if args.n is not None:
                raise ValidationError("--n and --target-rate: give one (--target-rate picks the number of runs)")
            args.n = runs_for_rate(args.target_rate)
            print(f"--target-rate {args.target_rate:g}: {args.n} runs bound the violation rate below it (95 %, exact) "
                  "if none of them violates")
        _check_common(args)
        spec = spec_from_args(args, None)      # checked once here, again with the arm's joints below
        if args.chunk is not None and args.chunk < 1:
            raise ValidationError(f"--chunk: accepted range is >= 1, got {args.chunk}")
        if args.devices is not None:
            from ..sim.sharding import batch_mesh

            batch_mesh(args.devices)  # refuses a count outside 1..len(jax.devices()) before anything is written
        if args.params:
            params, config, doc = load_params(args.params)
            scenario_name = args.scenario or doc.get("scenario", "experiment")
            if args.controller and args.controller != ("fcscc_ndob" if config.force_source == "observer" else "fcscc"):
                raise ValidationError(f"--controller {args.controller}: the params file is for {config.label}")
        else:
            scenario_name = args.scenario or "experiment"
            key = args.controller or "fcscc_ndob"
            params, config, doc = None, CONTROLLERS[key], None
        if args.label in ("paper", "paper_told_K"):
            raise ValidationError(f"--label: {args.label!r} is the name of a baseline column; choose another")
        if doc is not None:    # the arm the params were tuned for, unless another one is named
            tuned_for = doc.get("robot", "puma560")
            if args.robot is not None and args.robot != tuned_for:
                raise ValidationError(f"--robot {args.robot}: the params file {args.params} was tuned for "
                                      f"{tuned_for!r}; drop --robot or pass params of that arm")
            args.robot = tuned_for
        barrier = args.barrier or (config.barrier if doc is not None else "robust")
        if barrier != "robust":
            given = [flag for flag, v in (("--force-margin", args.force_margin), ("--belief-k-low", args.belief_k_low),
                                          ("--belief-k-high", args.belief_k_high),
                                          ("--belief-surface-offset", args.belief_surface_offset),
                                          ("--law-exponent", args.law_exponent)) if v is not None]
            if given:
                raise ValidationError(f"{', '.join(given)}: only the robust barrier uses "
                                      f"{'it' if len(given) == 1 else 'them'} (this run's barrier is {barrier}; add "
                                      "--barrier robust or drop the option)")
        scenario = paper_scenario(scenario_name, robot=_robot(args))
        if args.noise is None and doc is not None:   # the tuned gains checked under the noise they were tuned for
            args.noise = float((doc.get("problem") or {}).get("noise_std", 0.0) or 0.0)
        spec = spec_from_args(args, scenario.robot)
        from .montecarlo import resolve_engine

        resolve_engine(args.engine, spec.loop, spec.noise > 0 or spec.bias > 0)   # refused before anything is written
        key = "fcscc_ndob" if config.force_source == "observer" else "fcscc"
        paper_params = scenario.params[key]
        if params is None:
            params = paper_params
        margin = (args.force_margin if args.force_margin is not None
                  else default_force_margin(config.force_source, spec.noise, spec.bias))
        # a robust params file keeps its (tuned) margin unless --force-margin overrides it
        file_margin = doc is not None and config.barrier == "robust" and args.force_margin is None
        config = config.replace(barrier=barrier, singular_damping=args.singular_damping)
        from .loop_options import told_config

        config = told_config(config, spec.loop, args.untold_delay, robot=scenario.robot)
        if args.told_drops == "on":
            if spec.loop is None or not (spec.loop.drop_rate > 0 and np.isfinite(spec.loop.torque_rate_limit)):
                raise ValidationError("--told-drops on: this run's loop loses no command or has no rate limit (give "
                                      "--drop-rate and --torque-rate-limit, or --loop franka)")
            config = config.replace(command_drops=True)
        elif args.told_drops == "off":
            config = config.replace(command_drops=False)
        if barrier == "robust" and not file_margin:
            params = params.replace(barrier=params.barrier.replace(force_margin=jnp.asarray(margin, params.barrier.a.dtype)))
        if barrier == "robust" and float(params.barrier.contact_force) == 0:   # a threshold from the stated noise
            f_c = default_contact_force(config.force_source, spec.noise, spec.bias)
            params = params.replace(barrier=params.barrier.replace(contact_force=jnp.asarray(f_c, params.barrier.a.dtype)))
        check_controller_params(params, scenario.robot.n_joints)
        if config.force_source == "observer":
            check_observer_stability(scenario.robot, params, scenario.q0, scenario.dt)
        n_cols = 2 + bool(args.exact_baseline)
        if args.replay is not None:
            from ..validation import check_integer

            check_integer("--replay", args.replay, 0, spec.n - 1)
            names = _candidate_names(args, barrier, doc)
            if args.candidate is not None and args.candidate not in names:
                raise ValidationError(f"--candidate: one of {', '.join(names)} (this run's columns), got "
                                      f"{args.candidate!r}")
        elif args.candidate is not None:
            raise ValidationError("--candidate: only with --replay (a Monte Carlo runs every column)")
        claim = OutputFolder(args.out, args.force, need_bytes=DEFAULT_NEED_BYTES + 400 * n_cols * spec.n)
    except (ValidationError, OSError) as exc:
        return _refuse(exc)
    with claim as out:
        return _montecarlo_run(args, out, spec, scenario, config, params, paper_params, barrier, doc)


#: what ``--from`` takes from a saved ``montecarlo.json`` beside its spec (the options that are not draws)
FROM_OPTIONS = ("scenario", "robot", "tool", "controller", "barrier", "params", "force_margin", "label",
                "exact_baseline", "singular_damping", "untold_delay", "told_drops")
#: the options that may be given beside ``--from``
FROM_FREE = ("n", "target_rate", "engine", "chunk", "devices", "out", "force", "from_file", "func", "command", "replay",
             "candidate")
#: ``montecarlo.json`` keeps every run's measures in ``per_run`` up to this many runs (all of them are
#: always in ``montecarlo_runs.npz``)
JSON_PER_RUN_MAX = 10_000


def _file_sha256(path) -> str:
    import hashlib

    return hashlib.sha256(open(path, "rb").read()).hexdigest()


def _options_from(args):
    """``--from``: the saved run's options onto ``args`` (refusing the options it would override) and its
    spec as ``args.saved_spec``."""
    import json

    from ..validation import ValidationError

    path = args.from_file
    try:
        doc = json.loads(open(path, encoding="utf-8").read())
    except FileNotFoundError:
        raise ValidationError(f"--from {path}: no such file") from None
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise ValidationError(f"--from {path}: not a readable montecarlo.json ({str(exc)[:200]})") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("spec"), dict) or not isinstance(doc.get("options"), dict):
        raise ValidationError(f"--from {path}: not a montecarlo.json written by fccbf-jax montecarlo (no spec and "
                              "options; files from before --from existed cannot be rerun)")
    defaults = vars(build_parser().parse_args(["montecarlo"]))
    given = sorted(k for k, v in vars(args).items() if k not in FROM_FREE and k in defaults and v != defaults[k])
    if given:
        raise ValidationError(f"--from: {', '.join('--' + k.replace('_', '-') for k in given)} cannot be given beside "
                              f"it (the saved run sets them); accepted beside --from: --n, --target-rate, --engine, "
                              "--chunk, --devices, --out, --force")
    for k in FROM_OPTIONS:
        setattr(args, k, doc["options"].get(k, defaults[k]))
    if args.params is not None:
        want = doc["options"].get("params_sha256")
        try:
            now = _file_sha256(args.params)
        except OSError as exc:
            raise ValidationError(f"--from {path}: its params file {args.params} cannot be read ({exc})") from None
        if want is not None and now != want:
            raise ValidationError(f"--from {path}: its params file {args.params} has changed since that run "
                                  "(sha256 differs); rerun with --params instead")
    args.saved_spec = dict(doc["spec"], n=doc["spec"]["n"] if args.n is None else args.n)


def _candidate_label(args, barrier, doc):
    """The candidate column's name: ``--label``, else ``robust`` or ``tuned`` (a params file); None for the
    paper's barrier without a params file (its column is the paper's)."""
    return args.label or ("robust" if barrier == "robust" and doc is None else ("tuned" if doc is not None else None))


def _candidate_names(args, barrier, doc) -> list:
    """The Monte Carlo's columns: the paper's barrier, the candidate's (:func:`_candidate_label`), and
    ``paper_told_K`` with ``--exact-baseline``."""
    label = _candidate_label(args, barrier, doc)
    return ["paper"] + ([label] if label is not None else []) + (["paper_told_K"] if args.exact_baseline else [])


def _replay_run(args, out, spec, scenario, candidates) -> int:
    """``--replay I``: run I of the draws rolled out whole for each column (or ``--candidate``'s)."""
    from ..files import write_npz_atomic
    from ..status import describe_status
    from .montecarlo import replay
    from .plotting import plot_forces

    if args.candidate is not None:
        candidates = {args.candidate: candidates[args.candidate]}
    print(f"Replay of run {args.replay} of {spec.n} (seed {spec.seed}) on scenario {scenario.name!r}: "
          f"{', '.join(candidates)}, the jax.vmap loop, writing {out}")
    trajs = replay(scenario, candidates, spec, args.replay)
    arrays = {f"{nm}/{field}": np.asarray(v) for nm, tr in trajs.items() for field, v in tr._asdict().items()
              if v is not None}
    write_npz_atomic(out / f"replay_{args.replay}.npz", arrays)
    f_max = float(next(iter(candidates.values()))[0].barrier.force_max)
    for nm, tr in trajs.items():
        bits = int(np.bitwise_or.reduce(np.asarray(tr.status)))
        print(f"  {nm}: peak {float(np.nanmax(tr.force_normal)):.4f} N (F_max {f_max:g}), final "
              f"{float(tr.force_normal[-1]):.4f} N; status bits seen: {', '.join(describe_status(bits)) or 'none'}")
    plot_forces(trajs, f_max, out / f"replay_{args.replay}.png",
                f"{scenario.robot.name}, {scenario.name}: run {args.replay} of {spec.n} (seed {spec.seed})")
    print(f"wrote {out}/replay_{args.replay}.npz and replay_{args.replay}.png")
    return 0


def _montecarlo_run(args, out, spec, scenario, config, params, paper_params, barrier, doc) -> int:
    import json

    from .montecarlo import format_table, monte_carlo, plot_monte_carlo, plot_safety
    from .params_io import config_to_dict
    from ..files import write_text_atomic

    paper_cfg = config.replace(barrier="paper")
    candidates = {"paper": (paper_params, paper_cfg)}
    label = _candidate_label(args, barrier, doc)
    if label is not None:
        candidates[label] = (params, config)
    if args.exact_baseline:
        candidates["paper_told_K"] = (paper_params, paper_cfg, True)
    if args.replay is not None:
        return _replay_run(args, out, spec, scenario, candidates)
    told_truth = truth_line(spec.belief, [nm for nm, c in candidates.items() if len(c) > 2 and c[2]])
    if told_truth:
        print(told_truth)
    print(f"Monte Carlo: {spec.n} held-out runs x {len(candidates)} candidates on scenario {scenario.name!r}, "
          f"controller {config.label}, writing {out}")
    for line in spec.statement_breaks():
        print(f"  the world breaks the statement: {line}")
    from .montecarlo import resolve_engine

    engine, why = resolve_engine(args.engine, spec.loop, spec.noise > 0 or spec.bias > 0)
    if spec.loop is not None:
        told = "not told" if args.untold_delay else "told"
        print(f"  {spec.loop.describe()} (the controller is {told} its delays and filters)")
    print(f"engine: {engine} ({why})")
    res = monte_carlo(scenario, candidates, spec, chunk=args.chunk, devices=args.devices, engine=engine)
    table = format_table(res)
    if told_truth:
        table = told_truth + "\n\n" + table
    print(table)
    for nm, t in res["engine"]["timing"].items():
        rate = "" if t.get("steps_per_s") is None else f"; then {t['steps_per_s']:.3g} steps/s"
        print(f"  {nm}: {spec.n} runs in {t['seconds']:.1f} s with the {engine} engine (first chunk, build included, "
              f"{t['first_chunk_s']:.1f} s{rate})")
    keys = ("spec", "statement_breaks", "engine", "n", "seed", "steps", "reference", "reference_depth_m", "belief", "model_stiffness_N_per_m", "mismatch",
            "noise_std_N", "bias_N", "surface_offset_std_m", "belief_interval_N_per_m", "belief_surface_offset_m",
            "contact_law", "law_exponent", "force_max_N", "distribution", "exact", "barrier", "stats", "devices",
            "loop")
    doc_out = {k: res[k] for k in keys}
    doc_out.update(params_file=str(args.params) if args.params else None, scenario=scenario.name,
                   robot=scenario.robot.name,
                   controller=config_to_dict(config), force_margin_N=float(params.barrier.force_margin),
                   options={k: getattr(args, k) for k in FROM_OPTIONS})
    if told_truth:
        doc_out = {"told_truth": told_truth, **doc_out}
    if args.params:
        doc_out["options"]["params_sha256"] = _file_sha256(args.params)
    if spec.n <= JSON_PER_RUN_MAX:
        doc_out["per_run"] = {nm: {k: v.tolist() for k, v in m.items()} for nm, m in res["measures"].items()}
    from ..files import write_npz_atomic

    write_npz_atomic(out / "montecarlo_runs.npz",
                     {f"{nm}/{k}": np.asarray(v) for nm, m in res["measures"].items() for k, v in m.items()})
    write_text_atomic(out / "montecarlo.json", json.dumps(_json_safe(doc_out), indent=1, allow_nan=False) + "\n")
    write_text_atomic(out / "montecarlo.md", table)
    title = f"{scenario.robot.name}, {scenario.name}, {config.label}: " + " vs ".join(candidates)
    plot_monte_carlo(res, out / "montecarlo.png", title=title)
    plot_safety(res, out / "montecarlo_safety.png", title=title)
    print(f"wrote {out}/montecarlo.json, montecarlo.md, montecarlo_runs.npz, montecarlo.png and montecarlo_safety.png "
          f"(rerun: fccbf-jax montecarlo --from {out}/montecarlo.json)")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="fccbf-jax", description="Force-constrained safe compliance control in JAX.")
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("reproduce", help="reproduce the paper's simulation (sec. V) or experiment (sec. VI)")
    r.add_argument("--scenario", choices=("simulation", "experiment", "all"), default="simulation")
    _add_robot_args(r)
    r.add_argument("--out", default="fccbf-out/reproduce",
                   help="output folder (default: %(default)s); an existing non-empty folder is refused")
    r.add_argument("--force", action="store_true", help="write into an existing non-empty --out folder")
    r.add_argument("--metric", choices=("task", "torque"), default="task",
                   help="QP metric of the summary's FCSCC runs (the other one is run too, for metrics.json)")
    r.add_argument("--dtype", choices=("float64", "float32"), default="float64")
    r.add_argument("--barrier", choices=("paper", "robust"), default="paper",
                   help="the FCSCC runs' barrier (default: %(default)s, the reproduction)")
    r.add_argument("--k-interval", type=float, nargs=2, metavar=("LOW", "HIGH"), default=None,
                   help="the stiffness interval told to the robust barrier, N/m (default: the true stiffness)")
    from .loop_options import add_loop_args

    add_loop_args(r)
    r.set_defaults(func=_cmd_reproduce)
    m = sub.add_parser("mjx", help="the controllers on MuJoCo MJX plants (spring, MuJoCo contact, UR5e)")
    m.add_argument("--out", default="fccbf-out/mjx")
    m.add_argument("--force", action="store_true")
    m.add_argument("--steps", type=int, default=3000)
    _add_robot_args(m)
    m.add_argument("--barrier", choices=("paper", "robust"), default="paper",
                   help="the FCSCC runs' barrier; robust: told K in [100, 1000] N/m (Puma), [200, 2000] (UR5e)")
    add_loop_args(m)
    m.set_defaults(func=_cmd_mjx)
    mc = sub.add_parser("montecarlo", help="held-out Monte Carlo over surfaces: the paper's barrier vs the robust one "
                        "(or a params file), with what the controller is told set by the belief options")
    mc.add_argument("--params", default=None, help="params JSON (as written by fccbf-tune); default: the scenario's "
                    "paper gains")
    mc.add_argument("--scenario", choices=("experiment", "simulation"), default=None,
                    help="paper scenario (default: the params file's, else experiment)")
    mc.add_argument("--controller", choices=("fcscc", "fcscc_ndob"), default=None,
                    help="force sensor or NDOB (default: the params file's, else fcscc_ndob)")
    mc.add_argument("--barrier", choices=("paper", "robust"), default=None,
                    help="barrier of the candidate column (default: the params file's, else robust); the paper's "
                         "barrier with the paper's gains is always beside it")
    _add_robot_args(mc)
    mc.add_argument("--n", type=int, default=None, help="held-out runs (default: 256, or --target-rate's)")
    mc.add_argument("--target-rate", type=float, default=None, metavar="RATE",
                    help="run as many surfaces as bound the violation rate below RATE (95 %%, exact) if none "
                         "violates: 29956 for 1e-4 (instead of --n)")
    mc.add_argument("--from", dest="from_file", default=None, metavar="MONTECARLO_JSON",
                    help="rerun the Monte Carlo saved in this montecarlo.json (its draws, belief, loop, "
                         "controller and gains); only --n/--target-rate, --engine, --chunk, --devices, --out and "
                         "--force may be given beside it")
    mc.add_argument("--seed", type=int, default=12345, help="seed of the held-out draws (fccbf-tune trains on seed 0)")
    mc.add_argument("--k-low", type=float, default=100.0, help="plant stiffness range, N/m (default: 100-2000)")
    mc.add_argument("--k-high", type=float, default=2000.0)
    mc.add_argument("--k-dist", choices=("log-uniform", "uniform"), default="log-uniform")
    mc.add_argument("--contact", choices=("spring", "hertz", "hunt-crossley"), default="spring",
                    help="the plant's contact law (stiffness = equivalent linear stiffness at F_d); the controller "
                         "keeps its linear model")
    mc.add_argument("--tilt-std", type=float, default=0.0,
                    help="the true surface normal tilted by N(0, this) degrees about a random in-plane axis "
                         "(the controller keeps the believed normal; default: 0)")
    mc.add_argument("--slope", type=float, default=0.0,
                    help="the true surface turned by this many degrees so that it rises along the slide (default 0)")
    mc.add_argument("--slide-speed", type=float, default=0.0,
                    help="the reference slides along the believed surface at this speed, m/s (default 0)")
    b = mc.add_argument_group("what the controller is told (default: one fixed stiffness belief for every surface)")
    b.add_argument("--belief", choices=("fixed", "mismatch", "exact"), default=None,
                   help="fixed: one stiffness for every surface (--model-stiffness, default the range's geometric "
                        "mean; the case a robot meets); mismatch: the truth off by up to --mismatch; exact: each "
                        "surface's true stiffness and position (a best case, said in the output)")
    b.add_argument("--model-stiffness", type=float, default=None,
                   help="the fixed belief's stiffness, N/m (default: the geometric mean of --k-low and --k-high)")
    b.add_argument("--mismatch", type=float, default=0.0,
                   help="belief = true stiffness x (1 + U(-m, m)), 0 <= m < 1 (implies --belief mismatch)")
    b.add_argument("--belief-k-low", type=float, default=None,
                   help="the robust barrier's stated interval, N/m (default: --k-low .. --k-high)")
    b.add_argument("--belief-k-high", type=float, default=None)
    b.add_argument("--belief-surface-offset", type=float, default=None,
                   help="the robust barrier's bound on the surface position error, m (default: 3 x --surface-offset-std)")
    b.add_argument("--law-exponent", type=float, default=None,
                   help="the robust barrier's bound p_max on d log F / d log s (default: 1 for spring, 1.5 otherwise)")
    mc.add_argument("--surface-offset-std", type=float, default=0.0,
                    help="true surface position error along the normal, std in m (default: 0)")
    mc.add_argument("--noise", type=float, default=None, help="force-sensor noise std, N per axis per sample "
                    "(default: the training noise of a --params file from fccbf-tune, else 0; it affects "
                    "sensor-based controllers only)")
    mc.add_argument("--bias", type=float, default=0.0, help="force-sensor bias: each run's is U(-B, B) N per axis")
    mc.add_argument("--force-margin", type=float, default=None,
                    help="the robust barrier's force margin, N (default: 0.5 x --noise + --bias with a sensor, "
                         "0 with the NDOB)")
    mc.add_argument("--reference", choices=("per_stiffness", "fixed", "depth"), default="per_stiffness",
                    help="reference at the F_d position of the believed stiffness, the scenario's, or "
                         "--reference-depth past the believed surface")
    mc.add_argument("--reference-depth", type=float, default=None, help="m past the believed surface (--reference depth)")
    mc.add_argument("--exact-baseline", action="store_true",
                    help="add a column: the paper's barrier given each surface's true stiffness and position")
    mc.add_argument("--singular-damping", type=float, default=0.05,
                    help="damped least squares near singularities, lambda_max (0 = exact J^-1; default: %(default)s)")
    mc.add_argument("--steps", type=int, default=None, help="horizon (default: the scenario's 3000)")
    from .loop_options import add_loop_args

    add_loop_args(mc)
    mc.add_argument("--told-drops", choices=("auto", "on", "off"), default="auto",
                    help="tell the filter that a command may be lost (ControllerConfig.command_drops): its rate box "
                         "then also holds around the command before the last, so that the robot's rate limiter "
                         "does not clip the command after a lost one, at the cost of half the slew rate; auto "
                         "(default): on where the loop loses commands and reports the executed torque late (a "
                         "joint state older than the command), off elsewhere (docs/real_loop.md)")
    mc.add_argument("--engine", choices=("auto", "fused", "vmap"), default="auto",
                    help="fused: each chunk as one generated loop, built once and cached (a CPU with a C compiler: "
                         "the C loop; a CUDA GPU with nvcc: one CUDA kernel, without sensor noise); vmap: jax.vmap "
                         "of the XLA loop; auto (default): fused where it runs, with the reason printed and saved "
                         "where not")
    mc.add_argument("--chunk", type=int, default=None,
                    help="runs per compiled call (default: 1024 with the fused engine on a CPU, 32768 on a GPU, 256 "
                         "with vmap)")
    mc.add_argument("--devices", type=int, default=None,
                    help="split each chunk over this many of JAX's devices (default: all; GPUs, or hosts after "
                         "jax.distributed.initialize)")
    mc.add_argument("--label", default=None, help="name of the candidate column (default: robust, or tuned with --params)")
    mc.add_argument("--replay", type=int, default=None, metavar="I",
                    help="roll out run I (0 .. n-1) of these draws whole, with its own surface, noise and lost "
                         "commands, instead of the Monte Carlo: replay_I.npz (every trajectory field) and "
                         "replay_I.png; with --from, a saved run's")
    mc.add_argument("--candidate", default=None,
                    help="with --replay: only this column (paper, the candidate's label, paper_told_K)")
    mc.add_argument("--out", default="fccbf-out/montecarlo")
    mc.add_argument("--force", action="store_true", help="write into an existing non-empty --out folder")
    mc.set_defaults(func=_cmd_montecarlo)
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    return run_command(args.func, args)


def run_command(func, args) -> int:
    """``func(args)`` with the failures a run can meet after its checks as one line each, no traceback:
    a full disk or another OS error while writing (exit 1; a folder the run created is removed), a
    compiler that cannot build the generated code or a build cache that cannot be used safely (exit 1),
    an interrupt (exit 130). JAX's persistent compilation cache is on for the run
    (:func:`fccbf_jax.jaxc.enable_compilation_cache`: a second run loads what the first compiled;
    ``FCCBF_XLA_CACHE=0`` leaves it off)."""
    from ..jaxc import CacheError, CodegenError, enable_compilation_cache
    from ..validation import ValidationError

    try:
        enable_compilation_cache()
    except CacheError as exc:              # the run goes on, compiling everything itself
        print(f"warning: no compilation cache: {exc}", file=sys.stderr)
    try:
        return func(args)
    except ValidationError as exc:        # refused inside a library call the command made
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except (CodegenError, CacheError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except OSError as exc:
        where = f" ({exc.filename})" if getattr(exc, "filename", None) else ""
        print(f"error: {exc.strerror or exc}{where}; what this run had written was removed", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("interrupted; what this run had written was removed", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
