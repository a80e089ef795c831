"""Gradient tuning loop: optax Adam (with an optional cosine learning-rate
schedule and a per-coordinate trust region in log space) or L-BFGS (optax's,
with its zoom line search inside one jitted step), gradient clipping, a
progress bar, safe steps, a wall-clock budget and resumable checkpoints.

Safe steps: a step whose loss or gradient is not finite, or whose batch has a
divergent run, is not taken; the parameters move back halfway towards the
last good point (at most :data:`MAX_BACKTRACKS` times per step) and the
optimiser's state is kept. Every evaluation counts towards ``rollouts``.

Checkpoints (``checkpoint.npz`` in the output folder, written atomically
every ``checkpoint_every`` steps and at the end) hold the parameters, the
optimiser state, the best point and the history; :func:`tune` with
``resume=True`` continues from one, after checking it was made for the same
problem and optimiser settings.
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

from fccbf_jax import ValidationError

from .costs import TERMS

__all__ = ["OPTIMIZERS", "LR_SCHEDULES", "make_optimizer", "tune", "Progress", "load_checkpoint"]

OPTIMIZERS = ("adam", "lbfgs")
LR_SCHEDULES = ("constant", "cosine")
MAX_BACKTRACKS = 6
CHECKPOINT = "checkpoint.npz"


def make_optimizer(name: str = "adam", lr: float = 0.05, clip: float | None = 1.0, *, lr_schedule: str = "constant",
                   steps: int | None = None, max_delta: float | None = None):
    """optax transformation: Adam (learning rate ``lr``) after clipping the
    gradient's global norm to ``clip`` (None = off), or L-BFGS with optax's
    zoom line search (``lr``, ``clip``, ``lr_schedule``, ``max_delta`` unused:
    the line search sets the step and needs the true gradient).

    Adam's ``lr_schedule``: ``"constant"`` or ``"cosine"`` (from ``lr`` to
    ``lr / 100`` over ``steps``). ``max_delta``: a trust region in log space,
    every parameter moves at most this much per step (None = off).
    """
    if name not in OPTIMIZERS:
        raise ValidationError(f"optimizer: accepted values are {OPTIMIZERS}, got {name!r}")
    if not (np.isfinite(lr) and lr > 0):
        raise ValidationError(f"--lr (learning rate): accepted range is a finite number > 0, got {lr}")
    if clip is not None and not (np.isfinite(clip) and clip > 0):
        raise ValidationError(f"--clip (global gradient norm): accepted range is a finite number > 0 (0 or None: "
                              f"off), got {clip}")
    if lr_schedule not in LR_SCHEDULES:
        raise ValidationError(f"lr_schedule: accepted values are {LR_SCHEDULES}, got {lr_schedule!r}")
    if lr_schedule == "cosine" and not (steps is not None and int(steps) >= 1):
        raise ValidationError(f"steps: the cosine schedule needs the number of steps (>= 1), got {steps}")
    if max_delta is not None and not (np.isfinite(max_delta) and max_delta > 0):
        raise ValidationError(f"--max-delta (trust region, log units per step): accepted range is a finite number "
                              f"> 0 (or None), got {max_delta}")
    if name == "lbfgs":
        return optax.lbfgs()
    rate = optax.cosine_decay_schedule(lr, int(steps), alpha=0.01) if lr_schedule == "cosine" else lr
    chain = [optax.clip_by_global_norm(clip)] if clip else []
    chain.append(optax.adam(rate))
    if max_delta is not None:
        chain.append(optax.clip(max_delta))
    return optax.chain(*chain)


_STEP_CACHE: dict = {}


def _jitted_steps(problem, optimizer: str, opt_key, opt):
    """(step, update) for ``optimizer``, compiled once per problem key and settings.

    L-BFGS: one jitted step (gradient, zoom line search, update). Adam: the
    problem's shared compiled gradient plus a jitted optimiser update."""
    key = (problem.key, optimizer, opt_key)
    if key not in _STEP_CACHE:
        if optimizer == "lbfgs":
            def lbfgs_step(theta, opt_state, batch, smoothing, noise):
                value_fn = lambda th: problem.key.loss(th, batch, smoothing, noise)[0]  # noqa: E731
                (value, aux), grad = jax.value_and_grad(problem.key.loss, has_aux=True)(theta, batch, smoothing, noise)
                updates, opt_state = opt.update(grad, opt_state, theta, value=value, grad=grad, value_fn=value_fn)
                return (value, aux), grad, optax.apply_updates(theta, updates), opt_state

            _STEP_CACHE[key] = (jax.jit(lbfgs_step), None)
        else:
            def update(grad, opt_state, theta):
                updates, opt_state = opt.update(grad, opt_state, theta)
                return optax.apply_updates(theta, updates), opt_state

            _STEP_CACHE[key] = (None, jax.jit(update))
    return _STEP_CACHE[key]


class Progress:
    """A one-line progress bar on stderr (a log line every 10 % when not a terminal)."""

    def __init__(self, total: int, start: int = 0, enabled: bool = True, stream=None):
        self.total, self.done, self.t0 = total, start, time.perf_counter()
        self.start = start
        self.enabled = enabled
        self.stream = stream or sys.stderr
        self.tty = getattr(self.stream, "isatty", lambda: False)()
        self._last_logged = -1

    def update(self, step: int, text: str):
        self.done = step
        if not self.enabled:
            return
        frac = step / max(self.total, 1)
        el = time.perf_counter() - self.t0
        rate = el / max(step - self.start, 1)
        eta = rate * (self.total - step)
        bar = "#" * int(30 * frac) + "." * (30 - int(30 * frac))
        line = f"[{bar}] {step}/{self.total} {text} | {rate:.1f} s/step, ETA {eta / 60:.1f} min"
        if self.tty:
            self.stream.write("\r" + line[:200])
            if step >= self.total:
                self.stream.write("\n")
        else:
            decile = int(10 * frac)
            if decile != self._last_logged or step >= self.total:
                self._last_logged = decile
                self.stream.write(line + "\n")
        self.stream.flush()


def _strong(tree):
    """The tree with weakly typed leaves (Python-scalar origin) made strongly typed."""
    def leaf(x):
        return jax.lax.convert_element_type(x, jnp.result_type(x)) if hasattr(x, "dtype") else x
    return jax.tree_util.tree_map(leaf, tree)


def _tree_finite(tree) -> bool:
    return all(bool(np.all(np.isfinite(np.asarray(x)))) for x in jax.tree_util.tree_leaves(tree))


def _save_checkpoint(out: Path, state: dict):
    leaves_theta, _ = jax.tree_util.tree_flatten(state["theta"])
    leaves_best, _ = jax.tree_util.tree_flatten(state["best_theta"])
    leaves_opt, _ = jax.tree_util.tree_flatten(state["opt_state"])
    arrays = {f"theta_{i}": np.asarray(x) for i, x in enumerate(leaves_theta)}
    arrays.update({f"best_{i}": np.asarray(x) for i, x in enumerate(leaves_best)})
    arrays.update({f"opt_{i}": np.asarray(x) for i, x in enumerate(leaves_opt)})
    meta = {k: state[k] for k in ("step", "rollouts", "history", "best_loss", "settings", "elapsed_s", "divergent0")
            if k in state}
    arrays["meta"] = np.asarray(json.dumps(meta))
    tmp = out / (CHECKPOINT + ".tmp.npz")
    np.savez(tmp, **arrays)
    os.replace(tmp, out / CHECKPOINT)


def load_checkpoint(path, theta_like, opt_state_like) -> dict:
    """Read a checkpoint, restoring the trees with the structures of ``*_like``.

    A truncated, empty or foreign file raises :class:`ValidationError` (never
    a ``BadZipFile`` / ``EOFError`` / pickle traceback)."""
    try:
        return _read_checkpoint(path, theta_like, opt_state_like)
    except ValidationError:
        raise
    except Exception as exc:  # zipfile, EOF, pickle refusal, missing arrays, bad JSON: all "unreadable"
        raise ValidationError(f"--resume: {path} is not a readable fccbf-tune checkpoint ({type(exc).__name__}: "
                              f"{exc}); move it away to start afresh") from None


def _read_checkpoint(path, theta_like, opt_state_like) -> dict:
    with np.load(path, allow_pickle=False) as z:
        meta = json.loads(str(z["meta"]))
        td_t = jax.tree_util.tree_structure(theta_like)
        td_o = jax.tree_util.tree_structure(opt_state_like)
        n_t, n_o = td_t.num_leaves, td_o.num_leaves
        theta = jax.tree_util.tree_unflatten(td_t, [jnp.asarray(z[f"theta_{i}"]) for i in range(n_t)])
        best = jax.tree_util.tree_unflatten(td_t, [jnp.asarray(z[f"best_{i}"]) for i in range(n_t)])
        opt = jax.tree_util.tree_unflatten(td_o, [jnp.asarray(z[f"opt_{i}"]) for i in range(n_o)])
    return dict(meta, theta=theta, best_theta=best, opt_state=opt)


def check_tune_options(problem, theta0, *, optimizer="adam", steps=60, lr=0.05, clip=1.0, lr_schedule="constant",
                       max_delta=None, budget_s=None, checkpoint_every=5, out=None, resume=False):
    """Every option of :func:`tune` against its range, and the checkpoint to resume from against them,
    before anything is compiled or written: ``(optimizer, settings, loaded checkpoint or None)``."""
    if isinstance(steps, bool) or int(steps) != steps or int(steps) < 0:
        raise ValidationError(f"--steps (optimiser steps): accepted range is an integer >= 0, got {steps}")
    if budget_s is not None and not (np.isfinite(budget_s) and budget_s > 0):
        raise ValidationError(f"--budget (seconds): accepted range is a finite number > 0 (or none), got {budget_s}")
    if isinstance(checkpoint_every, bool) or int(checkpoint_every) != checkpoint_every or int(checkpoint_every) < 1:
        raise ValidationError(f"--checkpoint-every (steps): accepted range is an integer >= 1, got {checkpoint_every}")
    opt = make_optimizer(optimizer, lr, clip, lr_schedule=lr_schedule, steps=steps, max_delta=max_delta)
    settings = {"problem": json.loads(json.dumps(problem.to_dict(), default=str)),
                "optimizer": optimizer, "lr": lr, "clip": clip}
    if lr_schedule != "constant" or max_delta is not None:
        settings.update(lr_schedule=lr_schedule, max_delta=max_delta, steps=int(steps))
    loaded = None
    if resume:
        out = Path(out) if out is not None else None
        if out is None or not (out / CHECKPOINT).exists():
            raise ValidationError(f"--resume: no {CHECKPOINT} in {out}")
        loaded = load_checkpoint(out / CHECKPOINT, theta0, opt.init(theta0))
        if loaded["settings"] != settings:
            diff = sorted(k for k in set(settings) | set(loaded["settings"])
                          if settings.get(k) != loaded["settings"].get(k))
            raise ValidationError(f"--resume: the checkpoint in {out} was made with other settings ({', '.join(diff)}); "
                                  "rerun with the same options or start in a new --out")
    return opt, settings, loaded


def tune(problem, *, theta0=None, optimizer="adam", steps=60, lr=0.05, clip=1.0, lr_schedule="constant",
         max_delta=None, budget_s=None, out=None, resume=False, checkpoint_every=5, progress=True, log=print) -> dict:
    """Minimise ``problem.loss`` from ``theta0`` (default: the paper's gains).

    Stops after ``steps`` steps or, with ``budget_s``, when that many seconds
    of wall-clock have passed (no step starts after it; compilation counts
    unless it happened before, see :mod:`fccbf_tuning.compare`).

    Returns a dict with ``theta`` (best point), ``best_loss``, ``history``
    (one entry per step: loss, terms, grad norm, accepted, rollouts, time),
    ``snapshots`` (``time_s``, ``loss``, ``rollouts``, ``theta`` each time the
    best loss improved), ``rollouts`` (rollouts evaluated) and ``step``.
    """
    theta0 = problem.initial_theta() if theta0 is None else theta0
    opt, settings, loaded = check_tune_options(problem, theta0, optimizer=optimizer, steps=steps, lr=lr, clip=clip,
                                               lr_schedule=lr_schedule, max_delta=max_delta, budget_s=budget_s,
                                               checkpoint_every=checkpoint_every, out=out, resume=resume)
    out = Path(out) if out is not None else None
    state = {"step": 0, "rollouts": 0, "history": [], "best_loss": float("inf"), "elapsed_s": 0.0,
             "theta": theta0, "best_theta": theta0, "opt_state": opt.init(theta0), "settings": settings}
    if loaded is not None:
        state.update(loaded)
        log(f"resuming from step {state['step']} ({state['rollouts']} rollouts, best loss {state['best_loss']:.5g})")

    B = problem.batch_size
    opt_key = () if optimizer == "lbfgs" else (lr, clip, lr_schedule, int(steps) if lr_schedule != "constant" else 0,
                                               max_delta)
    step_fn, update_fn = _jitted_steps(problem, optimizer, opt_key, opt)
    smoothing = problem._smoothing(None)
    snapshots = []
    bar = Progress(int(steps), state["step"], enabled=progress)
    # strong types throughout: a jitted step that returns what it was given does not trace a second time
    theta, opt_state = _strong(state["theta"]), _strong(state["opt_state"])
    good = state["best_theta"] if state["step"] else theta
    t_start = time.perf_counter() - state["elapsed_s"]
    while state["step"] < int(steps):
        if budget_s is not None and time.perf_counter() - t_start >= budget_s:
            break
        k = state["step"]
        batch = problem.training_batch(k)
        noise = problem.sensor_error(B, k)
        accepted, backtracks = False, 0
        while True:
            if step_fn is None:
                (loss, aux), grad = problem.value_and_grad(theta, batch, noise=noise)
            else:
                (loss, aux), grad, new_theta, new_opt = step_fn(theta, opt_state, batch, smoothing, noise)
                # the line search's trial points are rollouts too (each a value and gradient of the batch)
                state["rollouts"] += B * int(optax.tree.get(new_opt, "num_linesearch_steps"))
            state["rollouts"] += B
            loss_f = float(loss)
            if "divergent0" not in state:  # runs that diverge already at the start are tolerated
                state["divergent0"] = int(aux["divergent"])
                if state["divergent0"]:
                    log(f"warning: {state['divergent0']} of {B} training runs diverge with the starting gains")
            ok = np.isfinite(loss_f) and _tree_finite(grad) and int(aux["divergent"]) <= state["divergent0"]
            if k == 0 and not ok:
                raise ValidationError("the starting gains give a non-finite loss or gradient on the training batch; "
                                      "start from other gains or use a larger barrier_smoothing")
            if ok or backtracks >= MAX_BACKTRACKS:
                accepted = ok
                break
            backtracks += 1  # move back halfway towards the last good point and re-evaluate
            theta = jax.tree_util.tree_map(lambda a, b: 0.5 * (a + b), theta, good)
        if ok:
            good = theta
            if loss_f < state["best_loss"]:
                state["best_loss"], state["best_theta"] = loss_f, theta
                snapshots.append({"time_s": time.perf_counter() - t_start, "loss": loss_f,
                                  "rollouts": state["rollouts"], "theta": theta})
            if step_fn is None:
                theta, opt_state = update_fn(grad, opt_state, theta)
            else:
                theta, opt_state = new_theta, new_opt
        else:
            theta = good
        gnorm = float(optax.tree.norm(grad)) if _tree_finite(grad) else float("nan")
        entry = {"step": k, "loss": loss_f, "grad_norm": gnorm, "accepted": bool(accepted), "backtracks": backtracks,
                 "rollouts": state["rollouts"], "time_s": time.perf_counter() - t_start,
                 "divergent": int(aux["divergent"]), "peak_max_N": float(aux["peak_max"])}
        entry.update({t: float(aux[t]) for t in TERMS})
        state["history"].append(entry)
        state["step"] = k + 1
        state["theta"], state["opt_state"] = theta, opt_state
        state["elapsed_s"] = time.perf_counter() - t_start
        bar.update(k + 1, f"loss {loss_f:.4g} (best {state['best_loss']:.4g}) peak {entry['peak_max_N']:.2f} N")
        if out is not None and (state["step"] % int(checkpoint_every) == 0 or state["step"] == int(steps)):
            _save_checkpoint(out, state)
    if out is not None and (int(steps) == 0 or state["step"] < int(steps)):
        _save_checkpoint(out, state)
    return {"theta": state["best_theta"], "last_theta": theta, "best_loss": state["best_loss"],
            "history": state["history"], "snapshots": snapshots, "rollouts": state["rollouts"],
            "step": state["step"], "elapsed_s": state["elapsed_s"]}
