"""``fccbf-tune``: tune a, b, Lambda and the impedance gains by gradient over a
stiffness batch (L-BFGS by default), compare with random search (or CMA-ES)
given the same wall-clock seconds, and check all of them on held-out
stiffness with the exact projection.

Writes to ``--out``: ``tuned_params.json`` (initial and tuned gains, loss per
step, the baseline, the held-out statistics; readable by ``fccbf-jax
montecarlo --params``), ``checkpoint.npz`` (``--resume`` continues from it),
``loss.png``, ``forces_before_after.png``, ``heldout.png`` and ``heldout.md``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time


def _loop(args):
    """The robot's loop of the options (``fccbf_jax.apps.loop_options``), checked against the arm's joints."""
    from fccbf_jax.apps.loop_options import loop_from_args, loop_options_given

    if not loop_options_given(args) and not args.untold_delay:
        return None     # no arm to load
    if args.untold_delay:
        from fccbf_jax import ValidationError

        raise ValidationError("--untold-delay: the tuner always tells the controller the loop it is tuned behind")
    if args.robot == "puma560" and args.tool is None:
        from fccbf_jax.robots.models import puma560

        robot = puma560()
    else:
        from fccbf_jax.robots.registry import load_robot

        robot = load_robot(args.robot, args.tool)
    return loop_from_args(args, robot)


#: ``fccbf-tune``'s defaults with the robust barrier (the honest problem; ``--barrier paper`` keeps the
#: paper's problem: NDOB, the true stiffness, no noise, the mean cost, 20 steps): the sensor FCSCC, one
#: fixed belief (the range's geometric mean), sensor noise 0.1 N, the CVaR of the worst quarter of the
#: batch, the force-limit terms from 0.3 N below F_max, L-BFGS stopped by the budget, 1000 held-out surfaces
ROBUST_DEFAULTS = {"controller": "fcscc", "noise": 0.1, "risk": "cvar", "limit_margin": 0.3, "budget": 150.0,
                   "steps": 1000, "holdout": 1000}
PAPER_DEFAULTS = {"controller": "fcscc_ndob", "noise": 0.0, "risk": "mean", "limit_margin": 0.0, "budget": None,
                  "steps": 20, "holdout": 128}


def resolve_defaults(args):
    """The options left at ``None`` filled from :data:`ROBUST_DEFAULTS` or :data:`PAPER_DEFAULTS` (by
    ``--barrier``), and the fixed belief of the robust problem; returns the names so filled."""
    table = ROBUST_DEFAULTS if args.barrier == "robust" else PAPER_DEFAULTS
    filled = [k for k, v in table.items() if getattr(args, k) is None]
    for k in filled:
        setattr(args, k, table[k])
    if args.noise and args.controller == "fcscc_ndob" and "noise" in filled:
        args.noise = 0.0        # the observer reads no force sensor
    if args.barrier == "robust" and args.model_stiffness is None and args.mismatch == 0:
        args.model_stiffness = float(abs(args.k_low) ** 0.5 * abs(args.k_high) ** 0.5)   # checked with the range
        filled.append("model_stiffness")
    if args.fused:
        if args.engine not in ("auto", "fused"):
            from fccbf_jax import ValidationError

            raise ValidationError(f"--fused and --engine {args.engine}: give one")
        args.engine = "fused"
    return filled


def told_truth_line(args) -> str:
    """The first line of fccbf-tune's outputs where the training controller is given each surface's true
    stiffness ("" where it is not)."""
    if args.model_stiffness is None and args.mismatch == 0:
        return ("NOTE: training tells the controller the TRUE stiffness of every surface (--barrier paper without "
                "--model-stiffness); the held-out check uses one fixed belief")
    return ""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="fccbf-tune", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="fccbf-out/tune", help="output folder (default: %(default)s)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--force", action="store_true", help="write into an existing non-empty --out folder")
    g.add_argument("--resume", action="store_true", help="continue from --out/checkpoint.npz (same options)")
    p.add_argument("--scenario", choices=("experiment", "simulation"), default="experiment",
                   help="paper scenario whose gains are the start (default: %(default)s, sec. VI: F_d = F_max = 10 N)")
    p.add_argument("--robot", default="puma560", metavar="NAME|FILE.urdf",
                   help="the arm: puma560 (default), panda, ur3, ur5, ur10 (optional example-robot-data "
                        "package) or a URDF file (with --tool)")
    p.add_argument("--tool", default=None, metavar="FRAME",
                   help="tool link of the URDF (default: the packaged arm's flange or TCP; required with a URDF file)")
    p.add_argument("--controller", choices=("fcscc_ndob", "fcscc"), default=None,
                   help="fcscc_ndob: force from the observer; fcscc: force sensor (default: fcscc with the robust "
                        "barrier, fcscc_ndob with --barrier paper)")
    p.add_argument("--metric", choices=("task", "torque"), default="task")
    p.add_argument("--tune", default=None,
                   help="groups to tune: poles (a, b), observer_gain, mass, damping, stiffness, margin (the robust "
                        "barrier's force margin) (default: all but margin; with --barrier robust all)")
    p.add_argument("--barrier", choices=("paper", "robust"), default="robust",
                   help="robust (default): the robust barrier told the interval --k-low..--k-high, trained and "
                        "checked with one fixed stiffness belief and sensor noise (the honest problem); paper: the "
                        "paper's barrier, trained told the TRUE stiffness of every surface unless --model-stiffness "
                        "is given (the paper's problem; said in the first line of every output)")
    b = p.add_argument_group("what the controller is told during training (default: one fixed belief with the "
                             "robust barrier, the true stiffness with --barrier paper)")
    b.add_argument("--model-stiffness", type=float, default=None,
                   help="one fixed stiffness belief, N/m (default: the geometric mean of --k-low and --k-high with "
                        "the robust barrier; the true stiffness with --barrier paper)")
    b.add_argument("--belief-k-low", type=float, default=None, help="robust barrier's interval (default: --k-low..--k-high)")
    b.add_argument("--belief-k-high", type=float, default=None)
    b.add_argument("--surface-offset-std", type=float, default=0.0, help="training surfaces' position error std, m")
    b.add_argument("--belief-surface-offset", type=float, default=None, help="robust barrier's offset bound, m (default 3 std)")
    b.add_argument("--tilt-std", type=float, default=0.0,
                   help="training surfaces' true normal tilted by N(0, this) degrees (the belief keeps its normal)")
    b.add_argument("--slope", type=float, default=0.0, help="training surfaces turned by this many degrees, rising "
                                                          "along the slide")
    b.add_argument("--slide-speed", type=float, default=0.0, help="the reference slides along the believed surface "
                                                                "at this speed during training, m/s")
    b.add_argument("--noise", type=float, default=None,
                   help="force-sensor noise std during training and in the held-out check, N (default: 0.1 for "
                        "the sensor with the robust barrier, else 0)")
    b.add_argument("--bias", type=float, default=0.0, help="force-sensor bias bound during training, N")
    b.add_argument("--force-margin", type=float, default=None,
                   help="robust barrier's starting force margin, N (default: 0.5 x --noise + --bias with a "
                        "sensor, 0 with the NDOB; the margin group starts at >= 0.1 %% of F_max)")
    b.add_argument("--heldout-model-stiffness", type=float, default=None,
                   help="the held-out check's fixed belief, N/m (default: --model-stiffness, else the geometric "
                        "mean of the stiffness range)")
    p.add_argument("--k-low", type=float, default=100.0, help="stiffness range N/m (default: 100-2000)")
    p.add_argument("--k-high", type=float, default=2000.0)
    p.add_argument("--k-dist", choices=("log-uniform", "uniform"), default="log-uniform")
    p.add_argument("--batch", type=int, default=16, help="training stiffnesses per step (default: %(default)s)")
    p.add_argument("--devices", type=int, default=1,
                   help="split each training batch over this many of JAX's devices (a divisor of --batch; "
                        "default: %(default)s)")
    p.add_argument("--resample", action="store_true", help="draw a new training batch every step")
    p.add_argument("--reference", choices=("per_stiffness", "fixed"), default="per_stiffness")
    p.add_argument("--mismatch", type=float, default=0.0, help="controller's stiffness = plant's x (1 + U(-m, m))")
    p.add_argument("--horizon", type=int, default=3000, help="steps at 1 kHz (default: %(default)s)")
    p.add_argument("--steps", type=int, default=None,
                   help="optimiser steps (default: 1000 with the robust barrier, stopped by --budget; 20 with "
                        "--barrier paper)")
    p.add_argument("--optimizer", choices=("adam", "lbfgs"), default="lbfgs",
                   help="L-BFGS with a zoom line search (default: within about 10 %% of the best held-out "
                        "objective at equal wall-clock on the constant-gain problems, where CMA-ES is lowest at "
                        "180 s (--baseline cmaes runs it beside); docs/tuning.md) or Adam")
    p.add_argument("--lr", type=float, default=0.08, help="Adam learning rate in log-parameters (default: %(default)s)")
    p.add_argument("--lr-schedule", choices=("constant", "cosine"), default="constant",
                   help="Adam: constant rate or cosine decay to lr/100 over --steps (default: %(default)s)")
    p.add_argument("--max-delta", type=float, default=None,
                   help="Adam: trust region, log units any parameter may move per step (default: off)")
    p.add_argument("--budget", type=float, default=None,
                   help="wall-clock seconds for the optimiser (stops before --steps if reached; default: "
                        f"{ROBUST_DEFAULTS['budget']:g} with the robust barrier, none with --barrier paper)")
    p.add_argument("--clip", type=float, default=1.0, help="global gradient-norm clip, 0 = off (default: %(default)s)")
    p.add_argument("--risk", choices=("mean", "cvar", "max"), default=None,
                   help="risk measure over the batch's run costs (default: cvar with the robust barrier, mean with "
                        "--barrier paper)")
    p.add_argument("--cvar-alpha", type=float, default=0.25, help="fraction of worst runs in the CVaR (default: %(default)s)")
    p.add_argument("--limit-margin", type=float, default=None,
                   help="N below F_max where the cost's force-limit terms start (default: "
                        f"{ROBUST_DEFAULTS['limit_margin']:g} with the robust barrier, 0 with --barrier paper)")
    p.add_argument("--weights", default="", help="cost weights on top of the defaults, e.g. 'tracking=1,excess=1e4'")
    p.add_argument("--smoothing", type=float, default=0.05,
                   help="projection smoothing for the gradient, m/s^2 (results use the exact projection)")
    p.add_argument("--contact-smoothing", type=float, default=0.0, help="contact smoothing for the gradient, m")
    p.add_argument("--seed", type=int, default=0, help="seed of the training batch")
    p.add_argument("--holdout", type=int, default=None,
                   help="held-out runs for the final check, one fixed belief (0 = skip; default: 1000 with the "
                        "robust barrier, 128 with --barrier paper)")
    p.add_argument("--holdout-seed", type=int, default=12345)
    p.add_argument("--baseline", choices=("random", "cmaes", "none"), default="random",
                   help="derivative-free baseline given the same wall-clock seconds as the optimiser (compiled "
                        "first): the (1+8) random search or CMA-ES (default: %(default)s)")
    p.add_argument("--singular-damping", type=float, default=0.05,
                   help="damped least squares near singularities, lambda_max (0 = the paper's exact J^-1; "
                        "default: %(default)s, engaged below LU pivot ratio 0.01)")
    p.add_argument("--checkpoint-every", type=int, default=5)
    from fccbf_jax.apps.loop_options import add_loop_args

    add_loop_args(p)
    p.add_argument("--engine", choices=("auto", "fused", "vmap"), default="auto",
                   help="fused: each training batch and its gradient, and the held-out check, as generated C "
                        "loops (CPU, a C compiler; the first build takes minutes, then cached); vmap: jax.vmap of "
                        "the XLA loop; auto (default): fused where it runs (the ideal loop, one device, constant "
                        "gains), with the reason printed and saved where not")
    p.add_argument("--fused", action="store_true", help="the same as --engine fused (kept for old scripts)")
    p.add_argument("--no-remat", action="store_true", help="do not checkpoint the scan body (more memory)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    from fccbf_jax.apps.cli import run_command

    return run_command(_main, args)


def _main(args) -> int:
    import jax

    jax.config.update("jax_enable_x64", True)
    import numpy as np

    from fccbf_jax import CONTROLLERS as fj_controllers
    from fccbf_jax import ValidationError
    from fccbf_jax.control.robust import default_force_margin
    from fccbf_jax.files import OutputFolder, check_output_dir
    from fccbf_jax.sim.batch import StiffnessDistribution

    from .costs import CostWeights
    from .optimize import CHECKPOINT, check_tune_options
    from .problem import TuningProblem

    log = lambda s: print(s, flush=True)  # noqa: E731
    try:   # every option, the problem and the checkpoint checked before anything is compiled or written
        resolve_defaults(args)
        if args.holdout < 0:
            raise ValidationError(f"--holdout (runs): accepted range is >= 0 (0 skips the check), got {args.holdout}")
        if not 0 <= args.seed < 2**32 or not 0 <= args.holdout_seed < 2**32:
            raise ValidationError(f"--seed/--holdout-seed: accepted range is 0 .. 2**32 - 1, got {args.seed}, "
                                  f"{args.holdout_seed}")
        if args.heldout_model_stiffness is not None and not (np.isfinite(args.heldout_model_stiffness)
                                                             and args.heldout_model_stiffness > 0):
            raise ValidationError(f"--heldout-model-stiffness (N/m): accepted range is a finite number > 0, got "
                                  f"{args.heldout_model_stiffness}")
        groups = (("poles", "observer_gain", "mass", "damping", "stiffness") + (("margin",) if args.barrier == "robust" else ())
                  if args.tune is None else tuple(s.strip() for s in args.tune.split(",") if s.strip()))
        interval = None if args.belief_k_low is None and args.belief_k_high is None else (
            args.belief_k_low if args.belief_k_low is not None else args.k_low,
            args.belief_k_high if args.belief_k_high is not None else args.k_high)
        margin = (args.force_margin if args.force_margin is not None
                  else default_force_margin(fj_controllers[args.controller].force_source, args.noise, args.bias))
        from .problem import resolve_tune_engine

        loop = _loop(args)
        engine, engine_reason = resolve_tune_engine(args.engine, loop, args.devices)
        problem = TuningProblem(
            scenario=args.scenario, robot=args.robot, tool=args.tool, controller=args.controller, metric=args.metric,
            distribution=StiffnessDistribution(args.k_low, args.k_high, args.k_dist), batch_size=args.batch,
            reference=args.reference, mismatch=args.mismatch, horizon=args.horizon,
            barrier_smoothing=args.smoothing, contact_smoothing=args.contact_smoothing,
            weights=CostWeights.parse(args.weights), tune=groups,
            seed=args.seed, resample=args.resample, remat=not args.no_remat, singular_damping=args.singular_damping,
            barrier=args.barrier, model_stiffness=args.model_stiffness, belief_interval=interval,
            surface_offset_std=args.surface_offset_std, belief_offset=args.belief_surface_offset,
            tilt_std=args.tilt_std, slope=args.slope, slide_speed=args.slide_speed,
            noise_std=args.noise, bias=args.bias, force_margin=margin, risk=args.risk, cvar_alpha=args.cvar_alpha,
            limit_margin=args.limit_margin, devices=args.devices,
            fused=engine == "fused", loop=loop)
        heldout_k = (args.heldout_model_stiffness if args.heldout_model_stiffness is not None
                     else args.model_stiffness if args.model_stiffness is not None
                     else float(np.sqrt(args.k_low) * np.sqrt(args.k_high)))
        problem.scene          # the arm, its tool and its start pose (inverse kinematics): refused here if wrong
        theta0 = problem.initial_theta()
        check_output_dir(args.out, force=args.force or args.resume)     # usable, before reading a checkpoint in it
        check_tune_options(problem, theta0, optimizer=args.optimizer, steps=args.steps, lr=args.lr,
                           clip=args.clip or None, lr_schedule=args.lr_schedule, max_delta=args.max_delta,
                           budget_s=args.budget, checkpoint_every=args.checkpoint_every, out=args.out,
                           resume=args.resume)
        claim = OutputFolder(args.out, args.force or args.resume, keep=(CHECKPOINT,))
    except (ValidationError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    with claim as out:
        return _run(args, out, problem, theta0, heldout_k, log, (engine, engine_reason))


def _run(args, out, problem, theta0, heldout_k, log, engine) -> int:
    import numpy as np

    from fccbf_jax import ValidationError
    from fccbf_jax.apps.montecarlo import format_table, monte_carlo, plot_monte_carlo
    from fccbf_jax.apps.params_io import FORMAT, VERSION, config_to_dict, params_to_dict
    from fccbf_jax.files import write_text_atomic

    from .optimize import tune
    from .params import describe
    from .plots import plot_before_after, plot_loss
    from .search import cma_es, random_search

    t_all = time.perf_counter()
    cfg = problem.config
    p0 = problem.initial_params
    truth = told_truth_line(args)
    if truth:
        log(truth)
    log(f"fccbf-tune: {problem.scenario} scenario, {cfg.label}, K {problem.distribution.kind} on "
        f"[{problem.distribution.low:g}, {problem.distribution.high:g}] N/m, batch {problem.batch_size}, "
        f"horizon {problem.horizon} steps, {args.optimizer} x {args.steps} steps"
        + (f" or {args.budget:g} s" if args.budget else "") + f"; writing {out}")
    if cfg.barrier == "robust":
        lo, hi = problem.belief_interval
        log(f"what the controller is told: the robust barrier's interval [{lo:g}, {hi:g}] N/m, "
            + (f"one fixed belief of {problem.model_stiffness:g} N/m" if problem.model_stiffness is not None
               else "the true stiffness") + f"; sensor noise {problem.noise_std:g} N")
    log(f"engine: {engine[0]} ({engine[1]})")
    log(f"start (paper's gains): a = {float(p0.barrier.a):g}, b = {float(p0.barrier.b):g}, "
        f"Lambda = {np.asarray(p0.observer.gain).round(3).tolist()}")
    log("compiling the rollout's loss, gradient step and the baseline's population loss (a few minutes on 2 cores; "
        "before any clock starts) ...")
    from .compare import warm_up

    try:
        warm_up(problem, (args.optimizer,) + ((args.baseline,) if args.baseline != "none" else ()), log=log)
        res = tune(problem, theta0=theta0, optimizer=args.optimizer, steps=args.steps, lr=args.lr,
                   clip=args.clip or None, lr_schedule=args.lr_schedule, max_delta=args.max_delta,
                   budget_s=args.budget, out=out, resume=args.resume, checkpoint_every=args.checkpoint_every,
                   progress=not args.quiet, log=log)
    except ValidationError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    log(f"gradient: best training loss {res['best_loss']:.5g} after {res['rollouts']} rollouts "
        f"({res['elapsed_s']:.0f} s)")

    batch = problem.training_batch(0)
    thetas = {"paper": theta0, "tuned": res["theta"]}
    baseline = None
    if args.baseline != "none":
        name = {"random": "random search", "cmaes": "CMA-ES"}[args.baseline]
        log(f"{name} for the same {res['elapsed_s']:.0f} s of wall-clock ...")
        search = random_search if args.baseline == "random" else cma_es
        baseline = search(problem, budget_s=max(res["elapsed_s"], 1e-3), theta0=theta0, progress=not args.quiet,
                          log=log)
        bname = "random_search" if args.baseline == "random" else "cmaes"
        thetas[bname] = baseline["theta"]
        log(f"{name}: best training loss {baseline['best_loss']:.5g} after {baseline['rollouts']} rollouts "
            f"({baseline['elapsed_s']:.0f} s)")
    train = {name: {"loss_smooth": float(problem.value(th, batch)[0]), "loss_exact": float(problem.value(th, batch, 0.0)[0])}
             for name, th in thetas.items()}
    for name, v in train.items():
        log(f"training batch, {name:>13s}: loss {v['loss_smooth']:.5g} (smooth projection), "
            f"{v['loss_exact']:.5g} (exact)")

    params = {name: problem.params_of(th) for name, th in thetas.items()}
    params["paper"] = problem.exact(p0)  # exactly the paper's values (no log/exp round trip)
    heldout = None
    if args.holdout > 0:
        log(f"held-out check: {args.holdout} runs per gain set, exact projection, seed {args.holdout_seed}, one fixed "
            f"stiffness belief of {heldout_k:g} N/m for every surface")
        cands = {n: (p, cfg) for n, p in params.items()}
        if cfg.barrier != "paper":
            cands["paper_barrier"] = (params["paper"], cfg.replace(barrier="paper"))
        heldout = monte_carlo(problem.scene, cands, args.holdout, seed=args.holdout_seed, engine=engine[0],
                              chunk=1000 if engine[0] == "fused" else 256,
                              distribution=problem.distribution, model_stiffness=heldout_k,
                              reference=problem.reference, steps=problem.horizon, progress=None,
                              belief_interval=problem.belief_interval, surface_offset_std=problem.surface_offset_std,
                              belief_offset=problem.belief_offset, noise_std=problem.noise_std, bias=problem.bias,
                              tilt_std=problem.tilt_std, slope=problem.slope, slide_speed=problem.slide_speed)
        table = format_table(heldout)
        if truth:
            table = truth.replace("training tells", "training told") + "\n\n" + table
        write_text_atomic(out / "heldout.md", table)
        log(table)
        plot_monte_carlo(heldout, out / "heldout.png", title=f"held-out stiffness, {cfg.label}")
        plot_before_after(heldout, out / "forces_before_after.png")
    plot_loss(res["history"], baseline, out / "loss.png", problem.weights,
              baseline_name={"random": "random search", "cmaes": "CMA-ES"}.get(args.baseline, ""))

    doc = {
        **({"told_truth": truth} if truth else {}),
        "format": FORMAT, "version": VERSION, "scenario": problem.scenario, "robot": problem.robot,
        "engine": {"name": engine[0], "reason": engine[1]},
        "controller": config_to_dict(cfg),
        "params": params_to_dict(params["tuned"]),
        "initial": params_to_dict(params["paper"]),
        "readable": {n: describe(p) for n, p in params.items()},
        "problem": json.loads(json.dumps(problem.to_dict(), default=str)),
        "optimizer": {"name": args.optimizer, "lr": args.lr, "clip": args.clip, "lr_schedule": args.lr_schedule,
                      "max_delta": args.max_delta, "budget_s": args.budget, "steps": res["step"],
                      "rollouts": res["rollouts"], "seconds": res["elapsed_s"]},
        "history": res["history"],
        "training_batch": {"plant_stiffness": np.asarray(batch.plant_stiffness).tolist(), **train},
        "baseline": None if baseline is None else {
            "method": {"random": "random search (1+8)-ES, 1/5 rule", "cmaes": "CMA-ES"}.get(args.baseline),
            "best_loss": baseline["best_loss"], "seconds": baseline["elapsed_s"],
            "rollouts": baseline["rollouts"], "history": baseline["history"],
            "params": params_to_dict(params[bname])},
        "heldout": None if heldout is None else {k: heldout[k] for k in ("n", "seed", "stats")},
        "total_seconds": time.perf_counter() - t_all,
    }
    write_text_atomic(out / "tuned_params.json", json.dumps(doc, indent=1) + "\n")
    log(f"wrote {out}/tuned_params.json, loss.png" + (", heldout.png, heldout.md, forces_before_after.png"
                                                       if heldout else "") + f" in {doc['total_seconds']:.0f} s")
    log(f"next: fccbf-jax montecarlo --params {out}/tuned_params.json --n 1000")
    return 0


if __name__ == "__main__":
    sys.exit(main())
