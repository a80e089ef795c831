"""Command line: ``fccbf-jax reproduce`` (also ``python -m fccbf_jax``)."""

from __future__ import annotations

import argparse
import sys


def _enable_x64(dtype: str):
    import jax

    jax.config.update("jax_enable_x64", dtype == "float64")


def _cmd_reproduce(args) -> int:
    _enable_x64(args.dtype)
    import jax.numpy as jnp

    from .reproduce import format_table, reproduce

    scenarios = ("simulation", "experiment") if args.scenario == "all" else (args.scenario,)
    for name in scenarios:
        out = args.out if len(scenarios) == 1 else f"{args.out}/{name}"
        print(f"[{name}] rolling out 3 controllers x 2 metrics (3 s at 1 kHz), writing {out}")
        try:
            res = reproduce(name, out, force=args.force, metric=args.metric, dtype=getattr(jnp, args.dtype))
        except FileExistsError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        print(format_table(res["all"]))
        print(f"wrote {res['out']}/summary.json, metrics.json and figures")
    return 0


def _cmd_mjx(args) -> int:
    _enable_x64("float64")
    from .reproduce_mjx import run_mjx

    print(f"MJX plants, {args.steps} steps at 1 kHz, writing {args.out} (MJX on a CPU takes minutes)")
    try:
        run_mjx(args.out, force=args.force, steps=args.steps)
    except FileExistsError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {args.out}/mjx_summary.json and mjx_forces.png")
    return 0


def _cmd_montecarlo(args) -> int:
    _enable_x64("float64")
    import json

    from .batch import StiffnessDistribution
    from .montecarlo import check_draws, format_table, monte_carlo, plot_monte_carlo
    from .params_io import config_to_dict, load_params
    from .reproduce import prepare_output_dir
    from .scenarios import CONTROLLERS, paper_scenario
    from .validation import ValidationError

    try:
        dist = StiffnessDistribution(args.k_low, args.k_high, args.k_dist)
        check_draws(args.n, args.noise, args.mismatch)  # before anything is written
        params, config, doc = load_params(args.params)
        out = prepare_output_dir(args.out, args.force)
    except (ValidationError, FileExistsError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    scenario = paper_scenario(doc.get("scenario", "simulation"))
    candidates = {}
    if not args.no_paper:
        key = next((k for k, c in CONTROLLERS.items() if c.force_source == config.force_source
                    and c.safety_filter == config.safety_filter), "fcscc_ndob")
        candidates["paper"] = (scenario.params[key], config)  # the same controller, the paper's gains
    candidates[args.label] = (params, config)
    print(f"Monte Carlo: {args.n} held-out runs x {len(candidates)} gain sets on scenario {scenario.name!r}, "
          f"controller {config.label}, writing {out}")
    try:
        res = monte_carlo(scenario, candidates, args.n, seed=args.seed, distribution=dist, mismatch=args.mismatch,
                          noise_std=args.noise, reference=args.reference, steps=args.steps, chunk=args.chunk)
    except ValidationError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    table = format_table(res)
    print(table)
    doc_out = {k: res[k] for k in ("n", "seed", "steps", "reference", "mismatch", "noise_std_N", "force_max_N",
                                   "distribution", "stats")}
    doc_out.update(params_file=str(args.params), scenario=scenario.name, controller=config_to_dict(config),
                   per_run={nm: {k: v.tolist() for k, v in m.items()} for nm, m in res["measures"].items()})
    (out / "montecarlo.json").write_text(json.dumps(doc_out, indent=1, default=float) + "\n")
    (out / "montecarlo.md").write_text(table)
    plot_monte_carlo(res, out / "montecarlo.png", title=f"{scenario.name}, {config.label}: paper vs {args.label}")
    print(f"wrote {out}/montecarlo.json, montecarlo.md and montecarlo.png")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="fccbf-jax", description="Force-constrained safe compliance control in JAX.")
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("reproduce", help="reproduce the paper's simulation (sec. V) or experiment (sec. VI)")
    r.add_argument("--scenario", choices=("simulation", "experiment", "all"), default="simulation")
    r.add_argument("--out", default="fccbf-out/reproduce",
                   help="output folder (default: %(default)s); an existing non-empty folder is refused")
    r.add_argument("--force", action="store_true", help="write into an existing non-empty --out folder")
    r.add_argument("--metric", choices=("task", "torque"), default="task",
                   help="QP metric of the summary's FCSCC runs (the other one is run too, for metrics.json)")
    r.add_argument("--dtype", choices=("float64", "float32"), default="float64")
    r.set_defaults(func=_cmd_reproduce)
    m = sub.add_parser("mjx", help="the controllers on MuJoCo MJX plants (spring, MuJoCo contact, UR5e)")
    m.add_argument("--out", default="fccbf-out/mjx")
    m.add_argument("--force", action="store_true")
    m.add_argument("--steps", type=int, default=3000)
    m.set_defaults(func=_cmd_mjx)
    mc = sub.add_parser("montecarlo", help="held-out Monte Carlo over stiffness: the paper's gains vs a params file")
    mc.add_argument("--params", required=True, help="params JSON (as written by fccbf-tune: tuned_params.json)")
    mc.add_argument("--n", type=int, default=256, help="held-out runs (default: %(default)s)")
    mc.add_argument("--seed", type=int, default=12345, help="seed of the held-out draws (fccbf-tune trains on seed 0)")
    mc.add_argument("--k-low", type=float, default=100.0, help="plant stiffness range, N/m (default: 100-2000)")
    mc.add_argument("--k-high", type=float, default=2000.0)
    mc.add_argument("--k-dist", choices=("log-uniform", "uniform"), default="log-uniform")
    mc.add_argument("--reference", choices=("per_stiffness", "fixed"), default="per_stiffness",
                    help="reference at the F_d position of the stiffness the controller assumes, or the scenario's")
    mc.add_argument("--mismatch", type=float, default=0.0,
                    help="controller's stiffness = plant's x (1 + U(-m, m)) (default: 0, exact model)")
    mc.add_argument("--noise", type=float, default=0.0, help="force-sensor noise std, N per axis per sample "
                    "(affects sensor-based controllers only)")
    mc.add_argument("--steps", type=int, default=None, help="horizon (default: the scenario's 3000)")
    mc.add_argument("--chunk", type=int, default=256, help="runs per compiled vmapped call")
    mc.add_argument("--label", default="tuned", help="name of the file's gains in the table")
    mc.add_argument("--no-paper", action="store_true", help="do not add the paper's gains as a baseline")
    mc.add_argument("--out", default="fccbf-out/montecarlo")
    mc.add_argument("--force", action="store_true", help="write into an existing non-empty --out folder")
    mc.set_defaults(func=_cmd_montecarlo)
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
