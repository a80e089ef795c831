"""Tuning methods compared at equal wall-clock on the same machine:
``python -m fccbf_tuning.compare``.

Every method starts from the paper's gains, gets the same seconds of
wall-clock (``--budget``) on the same problem and training draws (per seed),
and is scored on the same held-out draws: the problem's objective (its risk
measure over the runs' costs) on ``--heldout`` fresh surfaces, sensor noise
and bias, with the *exact* projection. The score at time ``T`` is that of the
best point (by training loss) the method had found by ``T``. Compilation
happens before the clocks start (all methods' functions, once per process)
and is reported apart; held-out scoring is outside the clocks.

Methods (:data:`METHODS`): ``lbfgs`` (optax L-BFGS with its zoom line search
in one jitted step), ``adam`` (Adam, cosine schedule over the steps that fit
the budget, a trust region of :data:`ADAM_MAX_DELTA` log units per step),
``adam_const`` (the former ``fccbf-tune`` default, lr 0.08), ``random``
(the (1+8) random search), ``cmaes`` (CMA-ES, default population).

Problems (:data:`PROBLEMS`): ``default`` (``fccbf-tune``'s: NDOB-FCSCC, the
true stiffness, 26 gains), ``robust`` (sensor FCSCC with the robust barrier,
one fixed belief of 450 N/m for the reference, sensor noise 0.1 N, CVaR of the
worst quarter of the runs, 27 gains with the margin) and ``schedule`` (the
default's gains as schedules over time, :data:`SCHEDULE_KNOTS` knots each:
208 parameters).

Writes ``compare.json`` (every run's snapshots, scores and settings),
``compare.md`` (median [min, max] over seeds per method and time),
``compare.png`` (held-out score vs wall-clock) and, for constant-gain
problems, ``params_<method>.json`` (each method's best gains over the seeds
by held-out score at the budget; ``fccbf-jax montecarlo --params`` reads
them) to ``--out``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time

import numpy as np

__all__ = ["METHODS", "PROBLEMS", "make_problem", "run_method", "heldout_draws", "heldout_score", "compare",
           "summary_table", "plot_compare", "main"]

METHODS = ("lbfgs", "adam", "adam_const", "random", "cmaes")
PROBLEMS = ("default", "robust", "schedule")
SCHEDULE_KNOTS = 8
ADAM_LR = 0.3
ADAM_MAX_DELTA = 0.3
REPORT_TIMES = (30, 60, 120, 180, 300, 600)


def make_problem(name: str, **overrides):
    """A :class:`~tuning.problem.TuningProblem` preset (see the module docstring)."""
    from fccbf_jax import ValidationError
    from fccbf_jax.control.robust import default_force_margin

    from .params import GROUPS
    from .problem import TuningProblem

    if name == "default":
        kw = {}
    elif name == "robust":
        kw = dict(controller="fcscc", barrier="robust", model_stiffness=450.0, noise_std=0.1, tune=GROUPS,
                  force_margin=default_force_margin("sensor", 0.1, 0.0), risk="cvar", cvar_alpha=0.25)
    elif name == "schedule":
        kw = dict(knots=SCHEDULE_KNOTS)
    else:
        raise ValidationError(f"problem: accepted values are {PROBLEMS}, got {name!r}")
    kw.update(overrides)
    return TuningProblem(**kw)


def _steps_for(budget_s, step_s):
    return max(1, int(budget_s / max(step_s, 1e-3)))


def warm_up(problem, methods, log=print) -> dict:
    """Compile every function ``methods`` use (before any clock); seconds per method."""
    import jax

    from .optimize import _jitted_steps, _strong, make_optimizer
    from .search import RANDOM_POPULATION, cma_es_population

    theta = problem.initial_theta()
    batch, noise = problem.training_batch(0), problem.sensor_error(problem.batch_size, 0)
    times = {}
    t = time.perf_counter()
    jax.block_until_ready(problem.value(theta, batch, noise=noise))
    jax.block_until_ready(problem.run_costs(theta, batch, 0.0, noise))
    times["value"] = time.perf_counter() - t
    for m in methods:
        t = time.perf_counter()
        if m in ("adam", "adam_const"):
            jax.block_until_ready(problem.value_and_grad(theta, batch, noise=noise))
            t1 = time.perf_counter()
            jax.block_until_ready(problem.value_and_grad(theta, batch, noise=noise))
            times["grad_step_s"] = time.perf_counter() - t1
        elif m == "lbfgs":
            opt = make_optimizer("lbfgs")
            step, _ = _jitted_steps(problem, "lbfgs", (), opt)
            jax.block_until_ready(step(_strong(theta), _strong(opt.init(theta)), batch, problem._smoothing(None),
                                       noise))
        else:
            size = (RANDOM_POPULATION if m == "random"
                    else cma_es_population(sum(np.size(v) for v in theta.values())))  # the sizes the searches use
            pop = jax.tree_util.tree_map(lambda v: jax.numpy.stack([v] * size), theta)
            jax.block_until_ready(problem.population_value(pop, batch, noise=noise))
        times[m] = time.perf_counter() - t
        log(f"  compiled {m}: {times[m]:.1f} s")
    return times


def run_method(problem, method: str, budget_s: float, *, grad_step_s: float | None = None, log=print) -> dict:
    """One method on ``problem`` (its ``seed`` sets the draws) for ``budget_s`` seconds."""
    from .optimize import tune
    from .search import cma_es, random_search

    seed = int(problem.seed)
    if method == "lbfgs":
        res = tune(problem, optimizer="lbfgs", steps=10**6, budget_s=budget_s, progress=False, log=log)
    elif method == "adam":
        steps = _steps_for(budget_s, grad_step_s or 5.0)
        res = tune(problem, optimizer="adam", steps=steps, lr=ADAM_LR, lr_schedule="cosine",
                   max_delta=ADAM_MAX_DELTA, budget_s=budget_s, progress=False, log=log)
    elif method == "adam_const":
        res = tune(problem, optimizer="adam", steps=10**6, lr=0.08, budget_s=budget_s, progress=False, log=log)
    elif method == "random":
        res = random_search(problem, budget_s=budget_s, seed=seed + 1, progress=False, log=log)
    elif method == "cmaes":
        res = cma_es(problem, budget_s=budget_s, seed=seed + 1, progress=False, log=log)
    else:
        from fccbf_jax import ValidationError

        raise ValidationError(f"method: accepted values are {METHODS}, got {method!r}")
    return res


def heldout_draws(problem, n: int, seed: int):
    """``n`` held-out runs (surfaces, beliefs, sensor errors) in chunks of the batch size."""
    from fccbf_jax import ValidationError

    B = problem.batch_size
    if int(n) < B or int(n) % B:
        raise ValidationError(f"heldout: accepted values are positive multiples of the batch size {B}, got {n}")
    ho = dataclasses.replace(problem, seed=int(seed), resample=True)
    return [(ho.training_batch(j), ho.sensor_error(B, j)) for j in range(int(n) // B)]


def heldout_score(problem, theta, draws) -> float:
    """The problem's risk measure over all held-out runs' costs, exact projection."""
    import jax.numpy as jnp

    costs = jnp.concatenate([problem.run_costs(theta, b, 0.0, e) for b, e in draws])
    return float(problem.aggregate(costs))


def _theta_at(snapshots, t, theta0):
    """The best point found by time ``t`` (the start before the first snapshot)."""
    idx = -1
    for i, s in enumerate(snapshots):
        if s["time_s"] <= t:
            idx = i
    return idx, (theta0 if idx < 0 else snapshots[idx]["theta"])


def check_compare(problem, methods, *, budget_s, seeds, heldout):
    """The options of :func:`compare` against their ranges (before anything compiles)."""
    from fccbf_jax import ValidationError

    if not (np.isfinite(budget_s) and budget_s > 0):
        raise ValidationError(f"--budget (seconds per run): accepted range is a finite number > 0, got {budget_s}")
    bad = [m for m in methods if m not in METHODS]
    if bad or not methods:
        raise ValidationError(f"--methods: accepted values are {METHODS}, got {list(methods)}")
    if int(seeds) < 1:
        raise ValidationError(f"--seeds: accepted range is >= 1, got {seeds}")
    if int(heldout) < 1 or int(heldout) % problem.batch_size:
        raise ValidationError(f"--heldout (runs): accepted is a positive multiple of the batch "
                              f"({problem.batch_size}), got {heldout}")


def compare(problem, methods=METHODS, *, budget_s=180.0, seeds=(0, 1, 2), report_times=None, heldout=64,
            heldout_seed=12345, log=print, on_run=None) -> dict:
    """Run every method for every seed; score the held-out draws at ``report_times``.

    ``on_run(doc)``, if given, is called after every (seed, method) run with the document so far (its
    ``runs`` hold the finished ones), so that a long comparison can save its progress.
    """
    check_compare(problem, methods, budget_s=budget_s, seeds=len(seeds), heldout=heldout)
    times = sorted({t for t in (report_times or REPORT_TIMES) if t < budget_s} | {float(budget_s)})
    draws = heldout_draws(problem, heldout, heldout_seed)
    log(f"compiling for {', '.join(methods)} ...")
    compile_s = warm_up(problem, methods, log)
    theta0 = problem.initial_theta()
    start_score = heldout_score(problem, theta0, draws)
    log(f"held-out score of the starting gains: {start_score:.5g} ({heldout} runs)")
    runs = []

    def document():
        return {"problem": json.loads(json.dumps(problem.to_dict(), default=str)), "methods": list(methods),
                "budget_s": float(budget_s), "seeds": [int(s) for s in seeds], "times_s": times,
                "heldout_runs": int(heldout), "heldout_seed": int(heldout_seed), "start_score": start_score,
                "compile_s": compile_s, "runs": runs}

    for seed in seeds:
        pb = dataclasses.replace(problem, seed=int(seed))
        for m in methods:
            t0 = time.perf_counter()
            res = run_method(pb, m, budget_s, grad_step_s=compile_s.get("grad_step_s"), log=lambda s: None)
            wall = time.perf_counter() - t0
            cache, scores = {}, []
            for t in times:
                idx, th = _theta_at(res["snapshots"], t, theta0)
                if idx not in cache:
                    cache[idx] = start_score if idx < 0 else heldout_score(pb, th, draws)
                scores.append(cache[idx])
            log(f"seed {seed} {m:>10s}: training {res['best_loss']:.5g}, {res['rollouts']} rollouts in {wall:.0f} s; "
                "held-out " + ", ".join(f"{t:g} s {s:.5g}" for t, s in zip(times, scores)))
            snaps = [{k: v for k, v in s.items() if k != "theta"} for s in res["snapshots"]]
            best = {k: np.asarray(v).tolist() for k, v in res["theta"].items()}
            runs.append({"method": m, "seed": int(seed), "training_loss": res["best_loss"],
                         "rollouts": res["rollouts"], "wall_s": wall, "times_s": times, "heldout": scores,
                         "snapshots": snaps, "best_theta": best})
            if on_run is not None:
                on_run(document())
    return document()


def _stats(doc):
    out = {}
    for m in doc["methods"]:
        arr = np.array([r["heldout"] for r in doc["runs"] if r["method"] == m])  # (seeds, times)
        out[m] = {"median": np.median(arr, 0), "min": arr.min(0), "max": arr.max(0)}
    return out


def summary_table(doc) -> str:
    """Markdown: held-out score per method and time, median [min, max] over seeds; the best median bold."""
    st, times = _stats(doc), doc["times_s"]
    head = "| method | " + " | ".join(f"{t:g} s" for t in times) + " |"
    lines = [head, "|---" * (len(times) + 1) + "|"]
    best = [min(st[m]["median"][i] for m in st) for i in range(len(times))]
    for m in doc["methods"]:
        cells = []
        for i in range(len(times)):
            med = st[m]["median"][i]
            txt = f"{med:.4g} [{st[m]['min'][i]:.4g}, {st[m]['max'][i]:.4g}]"
            cells.append(f"**{txt}**" if med == best[i] else txt)
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    lines.append(f"\nstart (the paper's gains): {doc['start_score']:.4g}; held-out: {doc['heldout_runs']} runs, "
                 f"seed {doc['heldout_seed']}, exact projection; median [min, max] over seeds {doc['seeds']}")
    return "\n".join(lines) + "\n"


def plot_compare(doc, path, title=None):
    """Held-out score vs wall-clock seconds: median over seeds, band = min to max."""
    from fccbf_jax.files import save_figure_atomic

    from .plots import _plt

    plt = _plt()
    st, times = _stats(doc), np.asarray(doc["times_s"])
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for m in doc["methods"]:
        (line,) = ax.plot(times, st[m]["median"], "o-", label=m)
        ax.fill_between(times, st[m]["min"], st[m]["max"], color=line.get_color(), alpha=0.15)
    ax.axhline(doc["start_score"], color="k", ls=":", lw=1, label="start (paper's gains)")
    ax.set_xscale("log")
    ax.set_xticks(times, [f"{t:g}" for t in times])
    ax.xaxis.set_minor_locator(plt.NullLocator())
    ax.set_yscale("log")
    ax.set_xlabel("wall-clock seconds of optimisation (compilation excluded)")
    ax.set_ylabel(f"held-out objective ({doc['heldout_runs']} runs, exact projection)")
    ax.set_title(title or f"tuning methods at equal wall-clock, median of {len(doc['seeds'])} seeds")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure_atomic(fig, path)
    plt.close(fig)


def write_params_files(problem, doc, out) -> list:
    """``params_<method>.json`` with each method's held-out-best gains (constant-gain problems only)."""
    import jax.numpy as jnp

    from fccbf_jax.files import write_text_atomic
    from fccbf_jax.apps.params_io import FORMAT, config_to_dict, params_to_dict

    if problem.knots:
        return []
    written = []
    for m in doc["methods"]:
        runs = [r for r in doc["runs"] if r["method"] == m]
        best = min(runs, key=lambda r: r["heldout"][-1])
        theta = {k: jnp.asarray(v) for k, v in best["best_theta"].items()}
        params = problem.params_of(theta)
        truth = truth_line(problem)
        body = {**({"told_truth": truth} if truth else {}), "format": FORMAT, "version": 1, "scenario": problem.scenario,
                "controller": config_to_dict(problem.config.replace(observer_checks=True)),
                "params": params_to_dict(params), "initial": params_to_dict(problem.exact(problem.initial_params)),
                "source": {"command": "tuning.compare", "method": m, "seed": best["seed"],
                           "budget_s": doc["budget_s"], "heldout_score": best["heldout"][-1]}}
        path = out / f"params_{m}.json"
        write_text_atomic(path, json.dumps(body, indent=1) + "\n")
        written.append(path.name)
    return written


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m fccbf_tuning.compare", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--problem", choices=PROBLEMS, default="default")
    p.add_argument("--methods", default=",".join(("lbfgs", "adam", "random", "cmaes")),
                   help=f"comma-separated, from {METHODS} (default: %(default)s)")
    p.add_argument("--budget", type=float, default=600.0, help="wall-clock seconds per run (default: %(default)s)")
    p.add_argument("--seeds", type=int, default=3, help="seeds 0..N-1 (default: %(default)s)")
    p.add_argument("--heldout", type=int, default=64, help="held-out runs, a multiple of the batch (default: %(default)s)")
    p.add_argument("--heldout-seed", type=int, default=12345)
    p.add_argument("--horizon", type=int, default=None, help="override the problem's horizon (steps)")
    p.add_argument("--batch", type=int, default=None, help="override the problem's batch size")
    p.add_argument("--out", default="fccbf-out/compare", help="output folder (default: %(default)s)")
    p.add_argument("--force", action="store_true", help="write into an existing non-empty --out")
    p.add_argument("--engine", choices=("auto", "fused", "vmap"), default="auto",
                   help="fused: each batch and its gradient as generated C loops (CPU, a C compiler); vmap: "
                        "jax.vmap of the XLA loop; auto (default): fused where it runs (not the schedule "
                        "problem), with the reason printed and saved")
    return p


def truth_line(problem) -> str:
    """The first line of the outputs of a problem whose controller is given each surface's true stiffness."""
    if problem.model_stiffness is None and float(problem.mismatch) == 0:
        return "NOTE: this problem tells the controller the TRUE stiffness of every surface (training and held-out)"
    return ""


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", True)
    from fccbf_jax import ValidationError
    from fccbf_jax.files import OutputFolder

    log = lambda s: print(s, flush=True)  # noqa: E731
    try:
        over = {k: v for k, v in (("horizon", args.horizon), ("batch_size", args.batch)) if v is not None}
        from .problem import resolve_tune_engine

        engine = resolve_tune_engine(args.engine, None, 1, SCHEDULE_KNOTS if args.problem == "schedule" else 0)
        problem = make_problem(args.problem, fused=engine[0] == "fused", **over)
        methods = tuple(s.strip() for s in args.methods.split(",") if s.strip())
        check_compare(problem, methods, budget_s=args.budget, seeds=args.seeds, heldout=args.heldout)
        claim = OutputFolder(args.out, args.force)
    except (ValidationError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    from fccbf_jax.apps.cli import run_command

    with claim as out:
        return run_command(lambda a: _run(a, out, problem, methods, log, engine), args)


def _run(args, out, problem, methods, log, engine=("vmap", "")) -> int:
    import jax

    from fccbf_jax.files import write_text_atomic

    t_all = time.perf_counter()
    truth = truth_line(problem)
    if truth:
        log(truth)
    log(f"engine: {engine[0]} ({engine[1]})")
    log(f"tuning.compare: problem {args.problem}, {methods}, {args.budget:g} s each, seeds 0..{args.seeds - 1}, "
        f"{jax.local_device_count()} {jax.default_backend()} device(s); writing {out}")
    partial = out / "partial.json"   # the finished runs so far; removed once compare.json is written

    def save_partial(doc):
        write_text_atomic(partial, json.dumps(doc, indent=1) + "\n")

    doc = compare(problem, methods, budget_s=args.budget, seeds=tuple(range(args.seeds)), heldout=args.heldout,
                  heldout_seed=args.heldout_seed, log=log, on_run=save_partial)
    doc["problem_name"] = args.problem
    doc["engine"] = {"name": engine[0], "reason": engine[1]}
    if truth:
        doc = {"told_truth": truth, **doc}
    doc["total_s"] = time.perf_counter() - t_all
    import platform

    doc["machine"] = {"cpu": platform.processor() or platform.machine(), "python": platform.python_version(),
                      "jax": jax.__version__}
    write_text_atomic(out / "compare.json", json.dumps(doc, indent=1) + "\n")
    table = summary_table(doc)
    write_text_atomic(out / "compare.md", (truth + "\n\n" if truth else "") + f"# problem {args.problem}\n\n" + table)
    plot_compare(doc, out / "compare.png", title=f"problem '{args.problem}': held-out objective vs wall-clock")
    files = write_params_files(problem, doc, out)
    partial.unlink(missing_ok=True)
    log(table)
    log(f"wrote {out}/compare.json, compare.md, compare.png{''.join(', ' + f for f in files)} "
        f"in {doc['total_s']:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
