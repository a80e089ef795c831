"""Which loop runs a rollout: the one engine switch of the Python API and the commands.

* ``"fused"``: the closed loop as one generated C loop on the CPU
  (:func:`fccbf_jax.jaxc.fused_loop`; its reverse mode is two more C loops), every run of a batch one
  lane of it. Built once per controller, arm structure and dtype (seconds to minutes, kept in the user's
  build cache), then many times faster than XLA's loop on a CPU (about 20x for one sec. V rollout,
  docs/library.md; more for batches, docs/performance.md).
* ``"vmap"``: the ``jax.lax.scan`` loop compiled by XLA (``jax.vmap`` over a batch); every backend, every
  option.
* ``"auto"`` (the default of :func:`~fccbf_jax.sim.rollout.rollout`,
  :func:`~fccbf_jax.sim.batch.batch_rollout`, the tuning problem and the commands): ``fused`` where it
  runs, else ``vmap``, and :func:`choose_engine` says why.

The fused C loop runs where JAX's backend is the CPU and a C compiler is found, for the ideal loop
(no :class:`~fccbf_jax.sim.loop.LoopSpec` other than the ideal one), constant gains (no ``schedule``)
and a filter without the limits' QP (:func:`~fccbf_jax.control.controller.limits_in_filter`). It works
under ``jax.jit``, ``jax.grad`` and ``jax.vmap`` of the rollout, the arm and ``dt`` included as traced
arguments (they then ride in the loop's carry instead of being folded into the C code).

    name, why = fj.choose_engine("auto", config=cfg)
"""

from __future__ import annotations

import logging

import jax

from ..validation import ValidationError

__all__ = ["ENGINES", "choose_engine", "fused_unavailable"]

#: the accepted values of every ``engine`` argument and ``--engine`` option
ENGINES = ("auto", "fused", "vmap")

log = logging.getLogger("fccbf_jax")


def fused_unavailable() -> str | None:
    """Why the fused C loop cannot run in this process (JAX's backend, no C compiler), or ``None``."""
    if jax.default_backend() != "cpu":
        return (f"JAX's backend here is {jax.default_backend()}; the fused C loop runs on the CPU "
                "(the Monte Carlo's CUDA kernel: fccbf-jax montecarlo --engine fused)")
    from ..jaxc import CodegenError, compiler_command

    try:
        compiler_command()
    except CodegenError as exc:
        return str(exc)
    return None


def choose_engine(engine: str = "auto", *, loop=None, schedule=None, config=None, what: str = "engine",
                  unavailable: str | None = None) -> tuple:
    """``(name, reason)``: ``"fused"`` or ``"vmap"`` for a rollout with these options, and why.

    ``engine``: one of :data:`ENGINES`; ``loop`` (a :class:`~fccbf_jax.sim.loop.LoopSpec`), ``schedule``
    (gains per sample) and ``config`` (a :class:`~fccbf_jax.control.controller.ControllerConfig`) are the
    rollout's. ``"fused"`` asked for where it cannot run raises a :class:`ValidationError` that says why
    and what to use; ``"auto"`` then gives ``"vmap"`` with the reason. ``what``: the argument's name in
    messages (``"--engine"`` for a command). ``unavailable``: a caller's own reason the fused loop cannot
    run here, in place of :func:`fused_unavailable` (the Monte Carlo's, on a GPU)."""
    if engine not in ENGINES:
        raise ValidationError(f"{what}: accepted values are {ENGINES}, got {engine!r}")
    if engine == "vmap":
        return "vmap", f"asked for ({what}=vmap)"
    why = None
    if loop is not None and not loop.is_ideal:
        why = f"the fused loop runs the ideal loop only; this rollout's robot loop is {loop.name!r}"
    elif schedule is not None:
        why = "the fused loop takes no schedule (constant gains only); this rollout has one"
    elif config is not None:
        from ..control.controller import limits_in_filter

        if limits_in_filter(config):
            why = ("the fused loop runs no filter QP (told torque, rate or joint limits with limits_in_filter: "
                   "a while loop the generated C does not evaluate)")
    if why is None:
        why = fused_unavailable() if unavailable is None else unavailable
    if why is None:
        return "fused", "the CPU and a C compiler: the loop runs as generated C"
    if engine == "fused":
        raise ValidationError(f"{what}=fused cannot run here: {why}; use {what}=vmap (or auto)")
    return "vmap", f"fused not available: {why}"


def log_choice(name: str, why: str, where: str) -> None:
    """The choice on the ``fccbf_jax`` logger (INFO; once per traced configuration, at trace time)."""
    log.info("fccbf-jax: %s runs on the %s engine (%s)", where, name, why)
