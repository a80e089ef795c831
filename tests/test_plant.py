"""The plant interface: a user's own plant runs in the library's one closed loop.

The plant here is written the way a user would write one around their own
simulator: its state is not ``(q, qd)`` but a dict with a sample counter, it
adds a joint-friction torque the analytic plant does not have, and it fails
(a NaN velocity) at a sample chosen by the test. The loop must serve it with
the same record, status bits and NaN guard as the library's plants.
"""

from __future__ import annotations

import dataclasses
import pathlib
import re

import jax
import jax.numpy as jnp
import numpy as np

import fccbf_jax as fj
from fccbf_jax.scenarios import paper_scenario
from fccbf_jax.sim.plant import AnalyticPlant, Observation
from conftest import RUN

STEPS = 150  # contact at ~0.06 s


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class FrictionPlant:
    """The analytic plant plus viscous joint friction, failing at sample ``fail_at``."""

    inner: AnalyticPlant
    friction: jax.Array  # (n,) N m s/rad
    fail_at: jax.Array  # sample index at which the step returns a NaN velocity

    dt = property(lambda self: self.inner.dt)
    normal = property(lambda self: self.inner.normal)
    q_min = property(lambda self: self.inner.q_min)
    q_max = property(lambda self: self.inner.q_max)

    def init(self, q0, qd0):
        return {"q": q0, "qd": qd0, "k": jnp.asarray(0)}

    def joints(self, state):
        return state["q"], state["qd"]

    def observe(self, state, frame) -> Observation:
        return self.inner.observe((state["q"], state["qd"]), frame)

    def step(self, state, obs, tau):
        q, qd = self.inner.step((state["q"], state["qd"]), obs, tau - self.friction * state["qd"])
        qd = jnp.where(state["k"] == self.fail_at, qd.at[0].set(jnp.nan), qd)
        return {"q": q, "qd": qd, "k": state["k"] + 1}


_loop = jax.jit(fj.closed_loop, static_argnames=fj.LOOP_STATIC_ARGNAMES)


def test_a_users_plant_runs_in_the_one_loop_with_its_guard():
    sc = paper_scenario("simulation")
    key = "fcscc"
    cfg, p = fj.CONTROLLERS[key], sc.params[key]
    inner = AnalyticPlant(robot=sc.robot, contact=sc.plant, dt=jnp.asarray(sc.dt))
    args = (p, sc.belief, sc.reference, sc.q0, sc.qd0)
    zero = jnp.zeros(6)

    # no friction, never failing: the library's own rollout, bit for bit
    plain = _loop(FrictionPlant(inner, zero, jnp.asarray(-1)), *args, config=cfg, steps=STEPS)
    ref = RUN(sc.robot, *args[:2], sc.plant, *args[2:], config=cfg, steps=STEPS, dt=sc.dt)
    for field in ("q", "force_normal", "gamma", "status"):
        np.testing.assert_array_equal(np.asarray(getattr(plain, field)), np.asarray(getattr(ref, field)), field)
    assert np.max(np.asarray(plain.force_normal)) > 1.0  # in contact within the horizon

    # friction is felt (the same compiled loop: only values change)
    rub = _loop(FrictionPlant(inner, jnp.full(6, 2.0), jnp.asarray(-1)), *args, config=cfg, steps=STEPS)
    assert not np.allclose(np.asarray(rub.q), np.asarray(plain.q))
    assert not np.any(np.asarray(rub.status) & fj.NONFINITE)

    # the plant fails at sample 100: flagged from there on, the state frozen at its last finite value
    fail = 100
    broken = _loop(FrictionPlant(inner, zero, jnp.asarray(fail)), *args, config=cfg, steps=STEPS)
    bad = (np.asarray(broken.status) & fj.NONFINITE) != 0
    assert not bad[:fail].any() and bad[fail:].all()
    np.testing.assert_array_equal(np.asarray(broken.q)[: fail + 1], np.asarray(plain.q)[: fail + 1])
    q = np.asarray(broken.q)
    assert np.all(np.isfinite(q)) and np.all(q[fail:] == q[fail])


def test_the_docs_plant_example_runs(capsys):
    """The own-plant block of docs/library.md: friction slows the approach, the limit holds."""
    text = (pathlib.Path(__file__).parents[1] / "docs" / "library.md").read_text()
    block = next(b for b in re.findall(r"```python\n(.*?)```", text, re.S) if "class WithFriction" in b)
    exec(compile(block, "docs/library.md", "exec"), {})
    out = capsys.readouterr().out.split("\n")
    peak = float(out[0])
    assert 45.0 < peak <= 50.0 + 1e-4
    assert "NONFINITE" not in out[1] and "FILTER_ACTIVE" in out[1]
