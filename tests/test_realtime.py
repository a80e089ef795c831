"""The controller in a user's 1 kHz loop: flat compiled step, export, NumPy reference (fccbf_jax.deploy.realtime)."""

import functools
import os
import re
import shutil
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fccbf_jax as fj
from fccbf_jax.deploy.numpy_step import numpy_controller_init, numpy_controller_step, numpy_params
from fccbf_jax.deploy.realtime import RealtimeController, flat_task_state


@pytest.fixture(scope="module")
def ndob_rt(sim):
    sc, trajs, _ = sim
    return sc, trajs["fcscc_ndob"], RealtimeController(sc.params["fcscc_ndob"], sc.belief, fj.CONTROLLERS["fcscc_ndob"],
                                                       sc.reference, robot=sc.robot, dt=sc.dt)


def _jax_replay(ctrl, tr):
    """The compiled JAX step over a rollout's samples: its states (before each call) and outputs."""
    q, qd, f = (np.asarray(x) for x in (tr.q, tr.qd, tr.force))
    state = np.asarray(ctrl.init(q[0], qd[0]))
    states, outs = [], []
    for k in range(len(q)):
        states.append(state)
        out, state = ctrl(state, ctrl.measurement(q[k], qd[k], f[k]))
        out, state = np.asarray(out), np.asarray(state)
        outs.append(out)
    return np.array(states), np.array(outs)


@pytest.fixture(scope="module")
def ndob_replay(ndob_rt):
    sc, tr, ctrl = ndob_rt
    return _jax_replay(ctrl, tr)


def test_flat_compiled_step_reproduces_the_rollout_bit_for_bit(ndob_rt, ndob_replay):
    """Fed the rollout's states and forces, the compiled step returns the rollout's torques exactly."""
    sc, tr, ctrl = ndob_rt
    _, outs = ndob_replay
    np.testing.assert_array_equal(outs[:, :6], np.asarray(tr.gamma))


def test_new_gains_without_recompiling(ndob_rt):
    sc, tr, ctrl = ndob_rt
    compiled = ctrl._step
    p = sc.params["fcscc_ndob"]
    softer = p.replace(impedance=p.impedance.replace(stiffness=0.5 * p.impedance.stiffness))
    q, qd, f = np.asarray(tr.q[400]), np.asarray(tr.qd[400]), np.asarray(tr.force[400])
    state = ctrl.init(q, qd)
    before = np.asarray(ctrl(state, ctrl.measurement(q, qd, f))[0])
    try:
        ctrl.set_gains(softer)
        after = np.asarray(ctrl(state, ctrl.measurement(q, qd, f))[0])
    finally:
        ctrl.set_gains(p)
    assert ctrl._step is compiled
    # the reference: the NumPy step (equal to the JAX step, tested below) with the new gains
    ts = fj.task_state(sc.robot, q, qd, sc.reference.orientation_frame)
    np_p = numpy_params(softer, sc.belief, sc.reference)
    _, ref_out = numpy_controller_step(np_p, fj.CONTROLLERS["fcscc_ndob"], numpy_controller_init(np_p, ts), ts, f,
                                       sc.dt)
    np.testing.assert_allclose(after[:6], ref_out["tau"], rtol=1e-12, atol=1e-9)
    assert not np.allclose(after[:6], before[:6])
    with pytest.raises(fj.ValidationError, match="impedance.stiffness"):
        ctrl.set_gains(p.replace(impedance=p.impedance.replace(stiffness=-p.impedance.stiffness)))


def test_task_mode_any_arm_matches_the_reference_step(sim):
    sc, trajs, _ = sim
    cfg = fj.CONTROLLERS["fcscc"]
    ctrl = RealtimeController(sc.params["fcscc"], sc.belief, cfg, sc.reference, n_joints=6, dt=sc.dt)
    tr = trajs["fcscc"]
    ts = fj.task_state(sc.robot, tr.q[300], tr.qd[300], sc.reference.orientation_frame)
    state = ctrl.init(ts)
    out, _ = ctrl(state, ctrl.measurement(ts, np.asarray(tr.force[300])))
    np_p = numpy_params(sc.params["fcscc"], sc.belief, sc.reference)
    _, ref = numpy_controller_step(np_p, cfg, numpy_controller_init(np_p, ts), ts, np.asarray(tr.force[300]), sc.dt)
    np.testing.assert_allclose(np.asarray(out)[:6], ref["tau"], rtol=1e-12, atol=1e-9)
    assert flat_task_state(ts).shape == (6 + 6 + 36 + 6 + 36 + 6 + 6,)


def test_bad_realtime_arguments(sim):
    sc, _, _ = sim
    args = (sc.params["fcscc"], sc.belief, fj.CONTROLLERS["fcscc"], sc.reference)
    with pytest.raises(fj.ValidationError, match="robot= .* or n_joints="):
        RealtimeController(*args)
    with pytest.raises(fj.ValidationError, match="dt"):
        RealtimeController(*args, n_joints=6, dt=0.0)


def test_exported_step_in_a_fresh_process_with_only_jax(ndob_rt, tmp_path):
    """The exported step, loaded where fccbf_jax is not importable, gives the library's torques bit for bit."""
    sc, tr, ctrl = ndob_rt
    folder = ctrl.export(tmp_path / "export")
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "x").write_text("keep")
    with pytest.raises(FileExistsError):
        ctrl.export(tmp_path / "mine")
    data = tmp_path / "replay.npz"
    np.savez(data, q=np.asarray(tr.q), qd=np.asarray(tr.qd), f=np.asarray(tr.force), tau=np.asarray(tr.gamma))
    script = textwrap.dedent(f"""
        import sys

        class Block:  # the library is installed here: make it unimportable
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] in ("fccbf_jax", "fccbf_tuning", "tuning"):
                    raise ImportError(f"blocked: {{name}}")

        sys.meta_path.insert(0, Block())
        sys.path.insert(0, {str(folder)!r})
        import numpy as np
        import fccbf_exported
        c = fccbf_exported.ExportedController({str(folder)!r})
        d = np.load({str(data)!r})
        state = c.init(np.concatenate([d["q"][0], d["qd"][0], np.zeros(3)]))
        taus = []
        for k in range(len(d["q"])):
            out, state = c.step(state, np.concatenate([d["q"][k], d["qd"][k], d["f"][k]]))
            taus.append(np.asarray(out)[:c.n_joints])
        assert "fccbf_jax" not in sys.modules
        try:
            import fccbf_jax  # noqa: F401
            sys.exit("fccbf_jax was importable")
        except ImportError:
            pass
        print(len(taus), np.array_equal(np.array(taus), d["tau"]))
    """)
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    res = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, cwd=tmp_path, env=env,
                         timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    assert res.stdout.split() == [str(sc.steps), "True"]


# -- the step generated as C ------------------------------------------------------------------------------------

needs_cc = pytest.mark.skipif(shutil.which("cc") is None, reason="no C compiler")


@needs_cc
def test_generated_c_step_equals_the_compiled_step(ndob_rt, ndob_replay, tmp_path):
    """The C step (generated from the step's jaxpr, cc -O2, ctypes), called on each of the 3000 states of the
    rollout, returns the compiled step's torques and next state to 1e-12 relative and the same status bits.

    (Each call is fed the JAX state: replaying the NDOB open loop, where the recorded q, qd do not answer the
    torques, a difference in the last bit grows by about 1.25x a step in both implementations alike.)"""
    sc, tr, ctrl = ndob_rt
    states, want = ndob_replay
    c = ctrl.compile_c(build_dir=tmp_path)
    # the generator shares local arrays between values whose lives do not overlap: the step's declared
    # locals fit a real-time thread's stack (without sharing they were 120 kB here)
    stack = int(re.search(r"fccbf_step\(\.\.\.\): locals about (\d+) bytes", c.fn.source).group(1))
    assert stack < 48_000, stack
    q, qd, f = (np.asarray(x) for x in (tr.q, tr.qd, tr.force))
    np.testing.assert_allclose(c.init(q[0], qd[0]), states[0], rtol=1e-13, atol=1e-13)
    got, nxt = zip(*(c(states[k], c.measurement(q[k], qd[k], f[k])) for k in range(len(q))))
    got, nxt = np.array(got), np.array(nxt)
    scale = np.abs(want[:, :6]).max()
    err = np.abs(got[:, :6] - want[:, :6]).max() / scale
    print(f"C step vs compiled step on {len(q)} states: max torque difference {err:.2e} of the largest torque")
    assert err < 1e-12
    np.testing.assert_allclose(nxt[:-1], states[1:], rtol=0, atol=1e-12 * (1 + np.abs(states).max()))
    np.testing.assert_array_equal(got[:, 6], want[:, 6])
    assert len(set(want[:, 6].tolist())) > 1   # the bits do change over the run
    k = 400
    p = sc.params["fcscc_ndob"]
    try:
        ctrl.set_gains(p.replace(impedance=p.impedance.replace(stiffness=0.5 * p.impedance.stiffness)))
        soft_ref, _ = ctrl(states[k], ctrl.measurement(q[k], qd[k], f[k]))
        soft_c, _ = c(states[k], c.measurement(q[k], qd[k], f[k]))
    finally:
        ctrl.set_gains(p)
    np.testing.assert_allclose(soft_c, np.asarray(soft_ref), rtol=1e-12, atol=1e-9)
    assert not np.allclose(soft_c[:6], got[k, :6])
    with pytest.raises(fj.ValidationError, match="meas"):
        c(states[0], np.zeros(3))


@needs_cc
@pytest.mark.skipif(shutil.which("c++") is None, reason="no C++ compiler")
def test_exported_c_runs_in_a_cpp_host(ndob_rt, ndob_replay, tmp_path):
    """examples/cpp_host/main.cpp, built against the export folder's C (no Python in the loop), on the
    rollout's measurements and states: the compiled step's torques to 1e-12 relative."""
    import pathlib

    sc, tr, ctrl = ndob_rt
    states, want = ndob_replay
    folder = ctrl.export(tmp_path / "export")
    host = pathlib.Path(__file__).parents[1] / "examples" / "cpp_host" / "main.cpp"
    obj, exe = tmp_path / "fccbf_controller.o", tmp_path / "replay"
    subprocess.run(["cc", "-O3", "-std=c99", "-c", str(folder / "fccbf_controller.c"), "-o", str(obj)], check=True)
    subprocess.run(["c++", "-O2", "-I", str(folder), str(host), str(obj), "-o", str(exe), "-lm"], check=True)
    meas = np.concatenate([np.asarray(x) for x in (tr.q, tr.qd, tr.force)], axis=1)
    meas.astype(np.float64).tofile(tmp_path / "meas.bin")
    states.astype(np.float64).tofile(tmp_path / "states.bin")
    res = subprocess.run([str(exe), str(tmp_path / "meas.bin"), str(tmp_path / "out.bin"),
                          str(tmp_path / "states.bin")], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    print(res.stdout.strip())
    out = np.fromfile(tmp_path / "out.bin").reshape(len(meas), ctrl.out_size)
    assert np.abs(out[:, :6] - want[:, :6]).max() < 1e-12 * np.abs(want[:, :6]).max()
    np.testing.assert_array_equal(out[:, 6], want[:, 6])
    # and on its own state, as in a robot's loop, it runs and its first torques agree
    res = subprocess.run([str(exe), str(tmp_path / "meas.bin"), str(tmp_path / "own.bin")], capture_output=True,
                         text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    own = np.fromfile(tmp_path / "own.bin").reshape(len(meas), ctrl.out_size)
    np.testing.assert_allclose(own[:20, :6], want[:20, :6], rtol=1e-9, atol=1e-9)


# -- the boundary of every step: lengths, dtypes and non-finite values (issue 26) --------------------------------

@pytest.fixture(scope="module")
def c_step(ndob_rt):
    if shutil.which("cc") is None:
        pytest.skip("no C compiler")
    return ndob_rt[2].compile_c()


@pytest.fixture(scope="module")
def exported(ndob_rt, tmp_path_factory):
    from fccbf_jax.deploy.realtime import load_exported

    return load_exported(ndob_rt[2].export(tmp_path_factory.mktemp("boundary") / "export"))


def _steps(ctrl, c, exp):
    """The three steps as ``f(state, meas)``."""
    return {"xla": ctrl, "c": c, "exported": exp.step}


@pytest.mark.parametrize("which", ["xla", "c", "exported"])
@pytest.mark.parametrize("bad, match", [
    ("short state", r"state: expected a flat array of shape \(36,\)"),
    ("long meas", r"meas: expected a flat array of shape \(15,\)"),
    ("float32 state", "state: expected dtype float64"),
    ("float32 meas", "meas: expected dtype float64"),
    ("matrix meas", r"meas: expected a flat array"),
])
def test_every_step_checks_its_inputs(ndob_rt, c_step, exported, which, bad, match):
    sc, tr, ctrl = ndob_rt
    q, qd, f = np.asarray(tr.q[100]), np.asarray(tr.qd[100]), np.asarray(tr.force[100])
    state, meas = np.asarray(ctrl.init(q, qd)), ctrl.measurement(q, qd, f)
    state, meas = {"short state": (state[:-1], meas), "long meas": (state, np.append(meas, 0.3)),
                   "float32 state": (state.astype(np.float32), meas),
                   "float32 meas": (state, meas.astype(np.float32)),
                   "matrix meas": (state, meas[None, :])}[bad]
    with pytest.raises(ValueError, match=match):     # fj.ValidationError (a ValueError) or the loader's own
        _steps(ctrl, c_step, exported)[which](state, meas)


def test_parts_gains_and_setpoint_are_checked_before_c_reads_them(ndob_rt, c_step):
    """The issue's cases: a short setpoint pose, a short init q, a short q with a long qd, short gains."""
    sc, tr, ctrl = ndob_rt
    q, qd, f = np.asarray(tr.q[100]), np.asarray(tr.qd[100]), np.asarray(tr.force[100])
    ref = sc.reference
    with pytest.raises(fj.ValidationError, match=r"reference.pose: expected shape \(6,\)"):
        ctrl.set_setpoint(ref.replace(pose=ref.pose[:3]))
    with pytest.raises(fj.ValidationError, match=r"q: expected shape \(6,\)"):
        c_step.init(q[:5], qd)
    with pytest.raises(fj.ValidationError, match=r"q: expected shape \(6,\)"):
        c_step.measurement(q[:5], np.append(qd, 0.3), f)
    with pytest.raises(fj.ValidationError, match="force: expected real numbers"):
        ctrl.measurement(q, qd, np.array(["1", "2", "3"]))
    good, state = ctrl.gains, np.asarray(ctrl.init(q, qd))
    try:
        ctrl.gains = good[:-4]
        for step in (c_step, ctrl):
            with pytest.raises(fj.ValidationError, match=r"gains: expected a flat array of shape \(61,\)"):
                step(state, c_step.measurement(q, qd, f))
    finally:
        ctrl.gains = good
    out, _ = c_step(state, c_step.measurement(q, qd, f))
    assert np.all(np.isfinite(out))


def test_a_nan_held_torque_and_a_nan_sample_give_a_finite_torque(ndob_rt, c_step, exported):
    """The held torque itself NaN (a state carried across a fault) and the sample non-finite: every step
    returns zero torque with HOLD and NONFINITE_INPUT, never NaN."""
    sc, tr, ctrl = ndob_rt
    q, qd, f = np.asarray(tr.q[100]), np.asarray(tr.qd[100]), np.asarray(tr.force[100])
    state = np.asarray(ctrl.init(q, qd)).copy()
    n = 6
    state[n + 5:2 * n + 5] = np.nan                       # last_tau (the layout of controller.json)
    meas = ctrl.measurement(np.full(6, np.nan), qd, f)
    for name, step in _steps(ctrl, c_step, exported).items():
        out, new = (np.asarray(x) for x in step(state, meas))
        assert np.array_equal(out[:6], np.zeros(6)), (name, out[:6])
        bits = int(out[6])
        assert bits & fj.status.HOLD and bits & fj.status.NONFINITE_INPUT, (name, fj.describe_status(bits))
        assert np.all(np.isfinite(new[n + 5:2 * n + 5])), name


try:
    from hypothesis import HealthCheck, given, settings
    from hypothesis import strategies as hst
except ImportError:      # hypothesis is a test extra
    given = None


if given is not None:
    @settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
    @given(which=hst.sampled_from(["state", "meas"]), length_delta=hst.integers(-17, 17),
           dtype=hst.sampled_from(["float64", "float32", "int64", "float16"]),
           nans=hst.lists(hst.integers(0, 40), max_size=4), stride=hst.sampled_from([1, 2]),
           inf=hst.booleans())
    def test_fuzz_the_c_step_boundary_against_the_xla_step(ndob_rt, c_step, which, length_delta, dtype, nans,
                                                           stride, inf):
        """Random lengths, dtypes, NaN/inf positions and strides: the C step refuses exactly what the XLA step
        refuses, with the same message, and where both run they return the same torque and bits, finite."""
        sc, tr, ctrl = ndob_rt
        q, qd, f = np.asarray(tr.q[200]), np.asarray(tr.qd[200]), np.asarray(tr.force[200])
        args = {"state": np.asarray(ctrl.init(q, qd)), "meas": ctrl.measurement(q, qd, f)}
        base = args[which]
        n = max(base.size + length_delta, 0)
        arr = np.resize(base, n * stride)[::stride].astype(dtype)        # a strided view where stride > 1
        if np.issubdtype(arr.dtype, np.floating):
            for i in nans:
                if i < n:
                    arr[i] = np.inf if inf else np.nan
        args[which] = arr
        outcome = {}
        for name, step in (("xla", ctrl), ("c", c_step)):
            try:
                out, new = step(args["state"], args["meas"])
                outcome[name] = (np.asarray(out), np.asarray(new))
            except fj.ValidationError as exc:
                outcome[name] = str(exc)
        if isinstance(outcome["xla"], str) or isinstance(outcome["c"], str):
            assert outcome["xla"] == outcome["c"]
            return
        (ox, nx), (oc, nc) = outcome["xla"], outcome["c"]
        assert np.all(np.isfinite(ox[:6])) and np.all(np.isfinite(oc[:6]))
        assert int(ox[6]) == int(oc[6]), (fj.describe_status(ox[6]), fj.describe_status(oc[6]))
        np.testing.assert_allclose(oc[:6], ox[:6], rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(nc, nx, rtol=1e-12, atol=1e-9)


# -- the NumPy reference ----------------------------------------------------------------------------------------

NUMPY_CONFIGS = {
    "fcscc": fj.CONTROLLERS["fcscc"],
    "fcscc_ndob": fj.CONTROLLERS["fcscc_ndob"],
    "torque_metric_damped": fj.ControllerConfig(metric="torque", singular_damping=0.05),
    "ndob_damped": fj.ControllerConfig(force_source="observer", singular_damping=0.05, singular_rcond=0.5),
    "impedance": fj.CONTROLLERS["impedance"],
}


_task_state = jax.jit(fj.task_state)


@functools.lru_cache(maxsize=None)
def _jax_step(name):
    cfg = NUMPY_CONFIGS[name]
    return jax.jit(lambda p, b, s, t, ref, f: fj.controller_step(p, b, cfg, s, t, ref, f, 1e-3))


@pytest.mark.parametrize("name", list(NUMPY_CONFIGS))
def test_numpy_step_equals_the_jax_step(sim, name):
    sc, _, _ = sim
    cfg = NUMPY_CONFIGS[name]
    key = "fcscc_ndob" if cfg.force_source == "observer" else "fcscc"
    params = sc.params[key]
    rng = np.random.default_rng(7)
    for trial in range(20):
        p = params.replace(barrier=params.barrier.replace(smoothing=jnp.float64(0.5 * (trial % 2))))
        q = np.asarray(sc.q0) + rng.normal(0, 0.4, 6)
        qd = rng.normal(0, 0.5, 6)
        force = rng.normal(0, 20, 3)
        ts = _task_state(sc.robot, q, qd, sc.reference.orientation_frame)
        state = fj.controller_init(p, cfg, ts)
        state = state._replace(observer=state.observer._replace(z=state.observer.z + rng.normal(0, 5, 6)))
        new, out = _jax_step(name)(p, sc.belief, state, ts, sc.reference, jnp.asarray(force))
        np_p = numpy_params(p, sc.belief, sc.reference)
        np_state = numpy_controller_init(np_p, ts)
        np_state["z"] = np.asarray(state.observer.z)
        np_new, np_out = numpy_controller_step(np_p, cfg, np_state, ts, force, 1e-3)
        scale = 1.0 + np.abs(np.asarray(out.tau)).max()
        np.testing.assert_allclose(np_out["tau"], np.asarray(out.tau), rtol=0, atol=1e-12 * scale)
        np.testing.assert_allclose(np_new["z"], np.asarray(new.observer.z), rtol=0,
                                   atol=1e-12 * (1 + np.abs(np.asarray(new.observer.z)).max()))
        assert np_out["status"] == int(out.status), (fj.describe_status(np_out["status"]),
                                                    fj.describe_status(out.status))
    # a non-finite force: the same defined answer
    _, out = _jax_step(name)(p, sc.belief, state, ts, sc.reference, jnp.array([np.nan, 0.0, 0.0]))
    _, np_out = numpy_controller_step(np_p, cfg, np_state, ts, np.array([np.nan, 0.0, 0.0]), 1e-3)
    np.testing.assert_allclose(np_out["tau"], np.asarray(out.tau), rtol=0, atol=1e-12 * scale)
    assert np_out["status"] == int(out.status)


def test_numpy_step_refuses_the_robust_barrier(sim):
    sc, _, _ = sim
    p = numpy_params(sc.params["fcscc"], sc.belief, sc.reference)
    ts = _task_state(sc.robot, sc.q0, sc.qd0, sc.reference.orientation_frame)
    with pytest.raises(fj.ValidationError, match="robust"):
        numpy_controller_step(p, fj.ControllerConfig(barrier="robust"), numpy_controller_init(p, ts), ts,
                              np.zeros(3), 1e-3)


def test_paced_loop_accounts_for_every_tick():
    """A late call skips the ticks it overran, never past the last one: calls + skipped == ticks."""
    import time

    from fccbf_jax.deploy.realtime import paced_loop

    seen = []

    def work(k):
        seen.append(k)
        if k == 0 or k >= 8:  # overrun by 3.5 periods; the second time past the end of the run
            time.sleep(3.5e-3)

    s = paced_loop(work, ticks=10, period=1e-3)
    # (on a loaded machine other calls may be late too: only what holds in every case is asserted)
    assert seen[0] == 0 and max(seen) < 10 and seen == sorted(set(seen))
    assert s["missed"] >= 1 and s["skipped"] >= 3 and s["calls"] == len(seen)
    assert s["calls"] + s["skipped"] == 10, s
    assert s["late_wakeups"] + s["overruns"] == s["missed"]


@pytest.mark.slow
def test_realtime_mujoco_example_headless(tmp_path):
    """examples/realtime_mujoco.py at 1 kHz wall clock for 3 s (robust barrier, not told K, 0.1 N noise).

    On time, the force stays below 1.02 F_max. If this (shared CI) machine missed a deadline, the plant ran on a
    held torque for those ticks, which can destabilise this arm near its wrist singularity (docs/realtime.md):
    that is not a test of the controller, so the paced run is then only checked for having run; the unpaced run
    of the same loop is checked in every case."""
    import importlib.util
    import json
    import pathlib

    pytest.importorskip("mujoco")
    path = pathlib.Path(__file__).parents[1] / "examples" / "realtime_mujoco.py"
    spec = importlib.util.spec_from_file_location("realtime_mujoco", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    for pace in (["--no-pace"], []):
        out = tmp_path / ("unpaced" if pace else "paced")
        assert mod.main(["--headless", "--seconds", "3", "--out", str(out), *pace]) == 0
        s = json.loads((out / "summary.json").read_text())
        assert (out / "force.png").stat().st_size > 0
        assert s["ticks"] == 3000 and s["calls"] == 3000 - s["skipped_ticks"]
        if pace or s["missed_deadlines"] == 0:
            assert s["peak_over_fmax"] <= 1.02, s
            assert s["final_force_N"] > 0.9 * 50.0, s  # and it does press on the surface
    assert mod.main(["--seconds", "0", "--out", str(tmp_path / "bad")]) == 2


@needs_cc
@pytest.mark.extended
def test_the_generated_c_step_with_the_limits_in_its_filter(tmp_path):
    """The controller told a rate limit and a command low-pass (the filter's QP, a while loop and a cond in
    the step) as generated C: the compiled step's torques to 1e-12 and the same status bits on 600 states
    of a rollout behind that loop, in many of which the limit shaped the torque."""
    from fccbf_jax.apps.loop_options import told_config
    from fccbf_jax.sim.loop import LoopSpec
    from fccbf_jax.status import FILTER_LIMITED

    sc = fj.paper_scenario("experiment")
    loop = LoopSpec(command_filter_hz=100.0, torque_rate_limit=1000.0, name="rate-1000")
    cfg = told_config(fj.CONTROLLERS["fcscc"], loop)
    run = jax.jit(functools.partial(fj.rollout, engine="vmap"), static_argnames=fj.STATIC_ARGNAMES)
    tr = run(sc.robot, sc.params["fcscc"], sc.belief, sc.plant, sc.reference, sc.q0, sc.qd0, config=cfg,
             steps=600, loop=loop, loop_seed=0)
    ctrl = RealtimeController(sc.params["fcscc"], sc.belief, cfg, sc.reference, robot=sc.robot, dt=sc.dt)
    c = ctrl.compile_c(build_dir=tmp_path)
    q, qd, f = (np.asarray(x) for x in (tr.q, tr.qd, tr.force))
    state, worst, limited = np.asarray(ctrl.init(q[0], qd[0])), 0.0, 0
    for k in range(len(q)):
        out, nxt = (np.asarray(x) for x in ctrl(state, ctrl.measurement(q[k], qd[k], f[k])))
        c_out, _ = c(state, c.measurement(q[k], qd[k], f[k]))
        c_out = np.asarray(c_out)
        worst = max(worst, float(np.abs(c_out[:6] - out[:6]).max() / (1 + np.abs(out[:6]).max())))
        assert c_out[6] == out[6], k
        limited += bool(int(out[6]) & FILTER_LIMITED)
        state = nxt
    assert worst < 1e-12 and limited > 50, (worst, limited)


@needs_cc
@pytest.mark.extended
def test_the_ndobs_generated_c_step_behind_the_franka_loop(tmp_path):
    """The Panda's NDOB-FCSCC joint-mode step told all of the franka loop (the executed torque reported, the
    joint rows held for the observer's estimate and its reconstruction: ``ndob.observer_reconstruction``)
    as generated C, against the compiled XLA step on the 300 states of a rollout behind that loop: the
    torques to 1e-9 (relative) and the status bits on all but at most 1 % of the states. Measured
    (2026-12-21): 1.9e-10 and no status difference; the reconstruction divides by ``dt Lambda``, which
    makes the rounding differences larger than the sensor step's (1.8e-11, docs/real_loop.md)."""
    from fccbf_jax.apps.loop_options import told_config
    from fccbf_jax.sim.loop import loop_preset

    sc = fj.paper_scenario("simulation", robot="panda")
    belief = sc.interval_belief(100.0, 2000.0)
    loop = loop_preset("franka", 7)
    cfg = told_config(fj.CONTROLLERS["fcscc_ndob"].replace(barrier="robust"), loop, robot=sc.robot)
    params = sc.params["fcscc_ndob"]
    tr = jax.jit(functools.partial(fj.rollout, engine="vmap"), static_argnames=fj.STATIC_ARGNAMES)(
        sc.robot, params, belief, sc.plant, sc.reference, sc.q0, sc.qd0, config=cfg, steps=300, dt=sc.dt,
        loop=loop, loop_seed=0)
    ctrl = RealtimeController(params, belief, cfg, sc.reference, robot=sc.robot, dt=sc.dt)
    c = ctrl.compile_c(build_dir=tmp_path)
    q, qd, f, applied = (np.asarray(x) for x in (tr.q, tr.qd, tr.force, tr.applied))
    state, worst, bits_differ = np.asarray(ctrl.init(q[0], qd[0])), 0.0, 0
    n = sc.robot.n_joints
    for k in range(len(q)):
        m = ctrl.measurement(q[k], qd[k], f[k], applied_torque=applied[k])
        out, nxt = (np.asarray(x) for x in ctrl(state, m))
        c_out, _ = c(state, c.measurement(q[k], qd[k], f[k], applied_torque=applied[k]))
        c_out = np.asarray(c_out)
        worst = max(worst, float(np.abs(c_out[:n] - out[:n]).max() / (1 + np.abs(out[:n]).max())))
        bits_differ += int(c_out[n] != out[n])
        state = nxt
    assert worst < 1e-9 and bits_differ <= 3, (worst, bits_differ)


@needs_cc
@pytest.mark.extended
@pytest.mark.skipif(shutil.which("c++") is None, reason="no C++ compiler")
def test_the_franka_torque_callback_host(tmp_path):
    """examples/cpp_host/franka_callback.cpp (the exported Panda controller told the franka loop, in a
    Franka torque callback's shape) on a recorded run behind that loop (its rows with the robot's
    ``tau_J_d``, the executed torque less gravity): the first command zero, then the compiled XLA step's
    torque (given ``tau_J_d`` plus gravity) less the model's gravity through libfranka's low-pass and rate
    limit from ``tau_J_d``, and the torque limits, to 1e-10 N m; the same status bits, the same clipped
    samples. The C build takes about 50 s."""
    import pathlib

    from fccbf_jax.apps.loop_options import told_config
    from fccbf_jax.sim.loop import loop_preset

    sc = fj.paper_scenario("experiment", robot="panda")
    belief = sc.interval_belief(100.0, 2000.0)
    loop = loop_preset("franka", 7)
    cfg = told_config(fj.CONTROLLERS["fcscc"].replace(barrier="robust"), loop, robot=sc.robot)
    tr = jax.jit(functools.partial(fj.rollout, engine="vmap"), static_argnames=fj.STATIC_ARGNAMES)(
        sc.robot, sc.params["fcscc"], belief, sc.plant, sc.reference, sc.q0, sc.qd0, config=cfg, steps=400,
        dt=sc.dt, loop=loop, loop_seed=0)
    assert cfg.reported_torque
    ctrl = RealtimeController(sc.params["fcscc"], belief, cfg, sc.reference, robot=sc.robot, dt=sc.dt)
    gravity = jax.jit(ctrl.gravity)
    tau_j_d = np.asarray(tr.applied) - np.asarray(jax.vmap(gravity)(tr.q))     # what a Franka reports
    meas = np.concatenate([np.asarray(x) for x in (tr.q, tr.qd, tr.force)] + [tau_j_d], axis=1)
    folder = ctrl.export(tmp_path / "export")
    assert "fccbf_gravity(q, g)" in (folder / "controller.json").read_text()
    host = pathlib.Path(__file__).parents[1] / "examples" / "cpp_host" / "franka_callback.cpp"
    obj, exe = tmp_path / "fccbf_controller.o", tmp_path / "franka_replay"
    subprocess.run(["cc", "-O3", "-std=c99", "-c", str(folder / "fccbf_controller.c"), "-o", str(obj)], check=True)
    subprocess.run(["c++", "-O2", "-std=c++17", "-I", str(folder), str(host), str(obj), "-o", str(exe), "-lm"],
                   check=True)
    meas.astype(np.float64).tofile(tmp_path / "meas.bin")
    res = subprocess.run([str(exe), str(tmp_path / "meas.bin"), str(tmp_path / "out.bin")], capture_output=True,
                         text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    print(res.stdout.strip())
    out = np.fromfile(tmp_path / "out.bin").reshape(-1, 9)
    assert len(out) == len(meas) and np.all(out[0] == 0.0)          # ran to the end; the first command zero
    # the callback's arithmetic on the compiled XLA step
    g = 1e-3 / (1e-3 + 1.0 / (2 * np.pi * 100.0))
    tau_max = np.asarray([87.0] * 4 + [12.0] * 3)
    state, want = ctrl.init(meas[0][:7], meas[0][7:14]), [np.zeros(9)]
    for k in range(1, len(meas)):
        grav = np.asarray(gravity(meas[k][:7]))
        o, state = ctrl(state, ctrl.measurement(meas[k][:7], meas[k][7:14], meas[k][14:17],
                                                applied_torque=meas[k][17:] + grav))
        o = np.asarray(o)
        last = meas[k][17:]
        tau = g * (o[:7] - grav) + (1 - g) * last
        sent = np.clip(np.clip(tau, last - 1.0, last + 1.0), -tau_max, tau_max)
        want.append(np.r_[sent, o[7], float(np.any(np.abs(sent - tau) > 1e-9))])
    want = np.asarray(want)
    np.testing.assert_allclose(out[:, :7], want[:, :7], rtol=0, atol=1e-10)
    np.testing.assert_array_equal(out[:, 7:], want[:, 7:])
    assert np.max(np.abs(out[1:, :7] - meas[1:, 17:])) <= 1.0 + 1e-12     # 1000 N m/s at 1 kHz, from tau_J_d
