"""Batches split over several devices give the results of one device.

Run in a fresh process with two forced CPU devices
(``XLA_FLAGS=--xla_force_host_platform_device_count=2``: the flag must be set
before JAX starts, and this test session has already started it with one).
"""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys

import pytest

from fccbf_jax import ValidationError
from fccbf_jax.sim.sharding import batch_mesh, shard_batch

ROOT = pathlib.Path(__file__).parents[1]

SCRIPT = r"""
import json, os
import jax
jax.config.update("jax_enable_x64", True)
import numpy as np
assert len(jax.devices()) == 2, jax.devices()
from fccbf_jax.apps.montecarlo import monte_carlo
from fccbf_jax.scenarios import CONTROLLERS, paper_scenario
from fccbf_tuning import TuningProblem

out = {}
sc = paper_scenario("simulation")  # contact at ~0.06 s
cand = {"ndob": (sc.params["fcscc_ndob"], CONTROLLERS["fcscc_ndob"])}
kw = dict(steps=250, chunk=4, model_stiffness=450.0, noise_std=0.1, bias=0.05, progress=None)
one = monte_carlo(sc, cand, 6, devices=1, **kw)
two = monte_carlo(sc, cand, 6, devices=2, **kw)
out["mc_devices"] = [one["devices"], two["devices"]]
def rel(a, b):
    a, b = np.asarray(a, float), np.asarray(b, float)
    if np.array_equal(a, b, equal_nan=True):
        return 0.0
    return float(np.max(np.abs(a - b)) / max(float(np.max(np.abs(a))), 1e-300))
out["mc_rel"] = {k: rel(one["measures"]["ndob"][k], two["measures"]["ndob"][k]) for k in one["measures"]["ndob"]}
out["mc_peak"] = float(np.max(one["measures"]["ndob"]["peak_force"]))

res = {}
for d in ((1, 2) if os.environ.get("FCCBF_SHARD_GRAD") else ()):
    pb = TuningProblem(engine="vmap", scenario="simulation", controller="fcscc", horizon=200, batch_size=4, singular_damping=0.0,
                       noise_std=0.1, remat=False, devices=d)
    batch = pb.training_batch()
    (loss, aux), g = pb.value_and_grad(pb.initial_theta(), batch)
    res[d] = (float(loss), {k: np.asarray(v) for k, v in g.items()},
              len(batch.plant.stiffness.sharding.device_set))
if res:
    out["loss"] = [res[1][0], res[2][0]]
    out["grad_rel"] = max(float(np.max(np.abs(res[1][1][k] - res[2][1][k])) / max(float(np.max(np.abs(res[1][1][k]))), 1e-300))
                          for k in res[1][1])
    out["batch_devices"] = [res[1][2], res[2][2]]
print("RESULT " + json.dumps(out))
"""


def _run_two_devices(gradient: bool) -> dict:
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
    if gradient:
        env["FCCBF_SHARD_GRAD"] = "1"
    proc = subprocess.run([sys.executable, "-c", SCRIPT], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=1200)
    assert proc.returncode == 0, proc.stderr[-3000:]
    line = next(x for x in proc.stdout.splitlines() if x.startswith("RESULT "))
    return json.loads(line[len("RESULT "):])


def _check_monte_carlo(out):
    assert out["mc_devices"] == [1, 2]
    # every run's measures: bit for bit or to 1e-12 (each device's program is compiled for its share
    # of the rows, and XLA may order a per-run sum differently for another batch size)
    assert max(out["mc_rel"].values()) <= 1e-12, out["mc_rel"]
    print("measures equal bit for bit:", sorted(k for k, v in out["mc_rel"].items() if v == 0.0))
    print("largest relative differences:", out["mc_rel"])
    assert out["mc_peak"] > 20.0  # the runs pressed on the surface


def test_two_devices_give_one_devices_monte_carlo():
    _check_monte_carlo(_run_two_devices(gradient=False))


@pytest.mark.extended
def test_two_devices_give_one_devices_results():
    """The Monte Carlo and the tuner's sharded loss and gradient (two more compiled gradients: about two
    minutes on the 2-core CI machine, hence the extended run)."""
    out = _run_two_devices(gradient=True)
    _check_monte_carlo(out)
    print("gradient:", out["grad_rel"], "loss:", out["loss"])
    assert out["batch_devices"] == [1, 2]
    # the loss is a mean over the batch: the reduction order may differ
    assert out["loss"][1] == pytest.approx(out["loss"][0], rel=1e-12, abs=0)

    assert out["grad_rel"] <= 1e-12, out


def test_bad_device_counts_and_batches_are_refused():
    with pytest.raises(ValidationError, match="devices"):
        batch_mesh(0)
    with pytest.raises(ValidationError, match="devices"):
        batch_mesh(10_000)
    import numpy as np

    mesh = batch_mesh(1)
    with pytest.raises(ValidationError, match="leading"):
        shard_batch((np.zeros(3), np.zeros(4)), mesh)
    placed = shard_batch({"k": np.arange(3.0)}, mesh)
    assert np.array_equal(np.asarray(placed["k"]), np.arange(3.0))
