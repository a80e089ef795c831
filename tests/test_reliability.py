"""Bad input is a ValidationError naming the entry (issue 15's cases that are
done): configurations, scenarios, rollout arguments, params files, tuning
checkpoints, and the Monte Carlo's observer-gain check."""

import json

import jax.numpy as jnp
import numpy as np
import pytest

import fccbf_jax as fj
from conftest import RUN
from fccbf_jax.apps.cli import main as fccbf_main
from fccbf_jax.apps.params_io import FORMAT, config_to_dict, load_params, params_to_dict


@pytest.mark.parametrize("kw, match", [
    (dict(force_source="magnet"), "force_source"), (dict(metric="l1"), "metric"),
    (dict(barrier="magic"), "barrier"), (dict(singular_damping=-1.0), "singular_damping"),
])
def test_bad_controller_config_is_a_validation_error(kw, match):
    with pytest.raises(fj.ValidationError, match=match):
        fj.ControllerConfig(**kw)
    assert issubclass(fj.ValidationError, ValueError)  # both except clauses work


def test_bad_scenario_and_rollout_arguments():
    with pytest.raises(fj.ValidationError, match="scenario"):
        fj.paper_scenario("moon")
    sc = fj.paper_scenario("simulation")
    cfg = fj.CONTROLLERS["fcscc"]
    for kw, match in ((dict(steps=0), "steps"), (dict(steps=5, integrator="leapfrog"), "integrator")):
        with pytest.raises(fj.ValidationError, match=match):
            fj.rollout(sc.robot, sc.params["fcscc"], sc.belief, sc.plant, sc.reference, sc.q0, sc.qd0,
                       config=cfg, **kw)
    with pytest.raises(fj.ValidationError, match="q0"):
        fj.rollout(sc.robot, sc.params["fcscc"], sc.belief, sc.plant, sc.reference, [[0.0, 1.0]] * 6, sc.qd0,
                   config=cfg, steps=5)


def test_lists_and_float32_states_are_promoted(sim):
    """A Python list for q0 and a float32 state with float64 gains run (in
    float64) and give the float64 run's trajectory."""
    sc, trajs, _ = sim
    ref = np.asarray(trajs["fcscc"].force_normal)[:40]
    q_list = [float(x) for x in np.asarray(sc.q0)]
    for q0, qd0 in ((q_list, [0.0] * 6), (jnp.asarray(sc.q0, jnp.float32), jnp.zeros(6, jnp.float32))):
        tr = RUN(sc.robot, sc.params["fcscc"], sc.belief, sc.plant, sc.reference, q0, qd0,
                 config=fj.CONTROLLERS["fcscc"], steps=40)
        assert tr.q.dtype == jnp.float64
        np.testing.assert_allclose(np.asarray(tr.force_normal), ref, atol=1e-3)


def _write(path, doc):
    path.write_text(json.dumps(doc))
    return path


@pytest.fixture(scope="module")
def good_doc():
    sc = fj.paper_scenario("experiment")
    return {"format": FORMAT, "scenario": "experiment", "params": params_to_dict(sc.params["fcscc_ndob"]),
            "controller": config_to_dict(fj.CONTROLLERS["fcscc_ndob"])}


def _bad(doc, path, value):
    d = json.loads(json.dumps(doc))
    *parents, last = path
    target = d
    for p in parents:
        target = target[p]
    if value is KeyError:
        del target[last]
    else:
        target[last] = value
    return d


@pytest.mark.parametrize("path, value, match", [
    (("controller",), KeyError, "section 'controller'"),
    (("params",), KeyError, "section 'params'"),
    (("params", "barrier"), KeyError, "section 'barrier'"),
    (("params", "impedance", "mass"), "heavy", r"params.impedance.mass: expected numbers"),
    (("params", "impedance", "damping"), KeyError, r"params.impedance.damping: missing"),
    (("params", "observer", "gain"), [-1.0] * 6, r"observer.gain.*> 0"),
    (("scenario",), "moon", "scenario"),
    (("controller", "force_source"), "magnet", "force_source"),
    (("controller", "metric"), "l1", "metric"),
    (("controller", "singular_damping"), -1.0, "singular_damping"),
    (("controller", "colour"), "red", "unknown entries"),
])
def test_bad_params_files_name_the_entry(tmp_path, good_doc, path, value, match):
    f = _write(tmp_path / "p.json", _bad(good_doc, path, value))
    with pytest.raises(fj.ValidationError, match=match):
        load_params(f)
    assert load_params(_write(tmp_path / "ok.json", good_doc))[1] == fj.CONTROLLERS["fcscc_ndob"]


def test_a_params_file_that_is_not_an_object(tmp_path):
    with pytest.raises(fj.ValidationError, match="not a fccbf-jax params file"):
        load_params(_write(tmp_path / "l.json", [1, 2, 3]))


def test_montecarlo_refuses_an_unstable_observer_gain(tmp_path, good_doc, capsys):
    """The eager rollout refuses Lambda = 1e6 (explicit Euler unstable at 1 kHz);
    the batched Monte Carlo does too, before anything runs or is written."""
    f = _write(tmp_path / "g.json", _bad(good_doc, ("params", "observer", "gain"), [1e6] * 6))
    out = tmp_path / "mc"
    assert fccbf_main(["montecarlo", "--params", str(f), "--n", "2", "--steps", "10", "--out", str(out)]) == 2
    assert "observer.gain" in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.parametrize("content", [b"", b"PK\x03\x04 truncated", bytes(range(256)) * 10])
def test_corrupt_checkpoints_are_a_clear_error(tmp_path, content):
    from tuning.optimize import load_checkpoint

    f = tmp_path / "checkpoint.npz"
    f.write_bytes(content)
    with pytest.raises(fj.ValidationError, match="not a readable fccbf-tune checkpoint"):
        load_checkpoint(f, {"poles": jnp.zeros(2)}, ())
