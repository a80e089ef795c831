"""Gradient tuning loop: optax Adam (default) or L-BFGS, gradient clipping,
a progress bar, safe steps and resumable checkpoints.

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

__all__ = ["OPTIMIZERS", "make_optimizer", "tune", "Progress", "load_checkpoint"]

OPTIMIZERS = ("adam", "lbfgs")
MAX_BACKTRACKS = 6
CHECKPOINT = "checkpoint.npz"


def make_optimizer(name: str = "adam", lr: float = 0.05, clip: float | None = 1.0):
    """optax transformation: Adam (learning rate ``lr``) after clipping the
    gradient's global norm to ``clip`` (None = off), or L-BFGS with optax's
    zoom line search (``lr`` and ``clip`` unused: the line search sets the
    step and needs the true gradient)."""
    if name not in OPTIMIZERS:
        raise ValidationError(f"optimizer: accepted values are {OPTIMIZERS}, got {name!r}")
    if not lr > 0:
        raise ValidationError(f"learning rate: accepted range is > 0, got {lr}")
    if clip is not None and not clip > 0:
        raise ValidationError(f"clip (global gradient norm): accepted range is > 0 (or None), got {clip}")
    if name == "lbfgs":
        return optax.lbfgs()
    chain = [optax.clip_by_global_norm(clip)] if clip else []
    return optax.chain(*chain, optax.adam(lr))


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


def tune(problem, *, theta0=None, optimizer="adam", steps=60, lr=0.05, clip=1.0, out=None, resume=False,
         checkpoint_every=5, progress=True, log=print) -> dict:
    """Minimise ``problem.loss`` from ``theta0`` (default: the paper's gains).

    Returns a dict with ``theta`` (best point), ``best_loss``, ``history``
    (one entry per step: loss, terms, grad norm, accepted, rollouts, time),
    ``rollouts`` (rollouts evaluated) and ``step``.
    """
    if int(steps) < 0:
        raise ValidationError(f"steps: accepted range is >= 0, got {steps}")
    theta0 = problem.initial_theta() if theta0 is None else theta0
    opt = make_optimizer(optimizer, lr, clip)
    settings = {"problem": json.loads(json.dumps(problem.to_dict(), default=str)),
                "optimizer": optimizer, "lr": lr, "clip": clip}
    out = Path(out) if out is not None else None
    state = {"step": 0, "rollouts": 0, "history": [], "best_loss": float("inf"), "elapsed_s": 0.0,
             "theta": theta0, "best_theta": theta0, "opt_state": opt.init(theta0), "settings": settings}
    if resume:
        if out is None or not (out / CHECKPOINT).exists():
            raise ValidationError(f"resume: no {CHECKPOINT} in {out}")
        loaded = load_checkpoint(out / CHECKPOINT, theta0, state["opt_state"])
        if loaded["settings"] != settings:
            diff = sorted(k for k in set(settings) | set(loaded["settings"])
                          if settings.get(k) != loaded["settings"].get(k))
            raise ValidationError(f"resume: the checkpoint in {out} was made with other settings ({', '.join(diff)}); "
                                  "rerun with the same options or start in a new --out")
        state.update(loaded)
        log(f"resuming from step {state['step']} ({state['rollouts']} rollouts, best loss {state['best_loss']:.5g})")

    B = problem.batch_size
    if optimizer == "lbfgs":
        def lbfgs_step(theta, opt_state, batch):
            value_fn = lambda th: problem.loss(th, batch)[0]  # noqa: E731
            (value, aux), grad = jax.value_and_grad(problem.loss, has_aux=True)(theta, batch)
            updates, opt_state = opt.update(grad, opt_state, theta, value=value, grad=grad, value_fn=value_fn)
            return (value, aux), grad, optax.apply_updates(theta, updates), opt_state

        step_fn = jax.jit(lbfgs_step)
    else:
        step_fn = None

    bar = Progress(int(steps), state["step"], enabled=progress)
    theta, opt_state = state["theta"], state["opt_state"]
    good = state["best_theta"] if state["step"] else theta
    t_start = time.perf_counter() - state["elapsed_s"]
    while state["step"] < int(steps):
        k = state["step"]
        batch = problem.training_batch(k)
        accepted, backtracks = False, 0
        while True:
            if step_fn is None:
                (loss, aux), grad = problem.value_and_grad(theta, batch)
                new_theta = new_opt = None
            else:
                (loss, aux), grad, new_theta, new_opt = step_fn(theta, opt_state, batch)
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
            if step_fn is None:
                updates, opt_state = opt.update(grad, opt_state, theta)
                theta = optax.apply_updates(theta, updates)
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
        if out is not None and (state["step"] % max(int(checkpoint_every), 1) == 0 or state["step"] == int(steps)):
            _save_checkpoint(out, state)
    if out is not None and int(steps) == 0:
        _save_checkpoint(out, state)
    return {"theta": state["best_theta"], "last_theta": theta, "best_loss": state["best_loss"],
            "history": state["history"], "rollouts": state["rollouts"], "step": state["step"],
            "elapsed_s": state["elapsed_s"]}
