"""Stiffness batches, force-sensor noise, params files, Monte Carlo statistics
and the two commands (``fccbf-jax montecarlo``, ``fccbf-tune``) on short
horizons. The commands reuse the compiled functions of tests/test_tuning.py
(equal problem, same chunk shapes)."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fccbf_jax as fj
from conftest import RUN
from fccbf_jax import ValidationError
from fccbf_jax.sim.batch import StiffnessDistribution, contact_batch, mismatched_stiffness
from fccbf_jax.apps.cli import main as fccbf_main
from fccbf_jax.apps.montecarlo import statistics
from fccbf_jax.apps.params_io import FORMAT, config_to_dict, load_params, params_to_dict


def test_stiffness_distributions():
    key = jax.random.key(0)
    for kind in ("uniform", "log-uniform"):
        d = StiffnessDistribution(100.0, 2000.0, kind)
        k = np.asarray(d.stratified(key, 1000))
        assert k.min() >= 100.0 and k.max() <= 2000.0
        mid = 1050.0 if kind == "uniform" else np.sqrt(100.0 * 2000.0)
        assert np.median(k) == pytest.approx(mid, rel=0.01)
        assert np.asarray(d.sample(key, 5)).shape == (5,)
    for bad in (dict(low=0.0), dict(low=300.0, high=200.0), dict(kind="normal"), dict(high=float("inf"))):
        with pytest.raises(ValidationError, match="stiffness"):
            StiffnessDistribution(**bad)
    with pytest.raises(ValidationError, match="mismatch"):
        mismatched_stiffness(key, jnp.ones(3), 1.5)


def test_contact_batch_places_the_reference_at_the_fd_position():
    sc = fj.paper_scenario("experiment")
    k = jnp.asarray([100.0, 700.0, 2000.0])
    b = contact_batch(sc, k)
    f = jax.vmap(lambda plant, ref: fj.normal_force(plant, fj.contact_force(plant, ref.pose[:3])))(b.plant, b.reference)
    np.testing.assert_allclose(np.asarray(f), sc.force_desired, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(b.reference.pose[:, :2]), np.asarray(sc.reference.pose[None, :2]).repeat(3, 0))
    # the controller places it with the stiffness it believes in
    bm = contact_batch(sc, k, model_stiffness=2.0 * k)
    f = jax.vmap(lambda plant, ref: fj.normal_force(plant, fj.contact_force(plant, ref.pose[:3])))(bm.plant, bm.reference)
    np.testing.assert_allclose(np.asarray(f), sc.force_desired / 2.0, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(bm.model_stiffness), 2.0 * np.asarray(k))
    fixed = contact_batch(sc, k, reference="fixed")
    np.testing.assert_allclose(np.asarray(fixed.reference.pose), np.asarray(sc.reference.pose)[None].repeat(3, 0))
    with pytest.raises(ValidationError, match="reference"):
        contact_batch(sc, k, reference="moving")
    with pytest.raises(ValidationError, match="plant_stiffness"):
        contact_batch(sc, jnp.asarray([100.0, -5.0]))
    with pytest.raises(ValidationError, match="model_stiffness"):
        contact_batch(sc, k, model_stiffness=k[:2])


def test_force_noise_reaches_the_sensor_controller_only(sim):
    sc, trajs, _ = sim
    noise = 0.5 * jax.random.normal(jax.random.key(3), (sc.steps, 3))
    for key, changed in (("fcscc", True), ("fcscc_ndob", False)):
        tr = RUN(sc.robot, sc.params[key], sc.belief, sc.plant, sc.reference, sc.q0, sc.qd0, config=fj.CONTROLLERS[key],
                 steps=sc.steps, dt=sc.dt, force_noise=noise)
        diff = float(jnp.max(jnp.abs(tr.force_normal - trajs[key].force_normal)))
        assert (diff > 1e-3) if changed else (diff == 0.0), (key, diff)
        if changed:  # the controller saw the noisy reading, the record is the true force
            f_true = jax.vmap(lambda p: fj.contact_force(sc.plant, p))(tr.pose[:, :3])
            np.testing.assert_allclose(np.asarray(tr.force), np.asarray(f_true), atol=1e-12)
    with pytest.raises(ValidationError, match="force_noise"):
        RUN(sc.robot, sc.params["fcscc"], sc.belief, sc.plant, sc.reference, sc.q0, sc.qd0, config=fj.CONTROLLERS["fcscc"],
            steps=sc.steps, dt=sc.dt, force_noise=noise[:10])


def test_statistics_of_known_measures():
    peak = np.array([9.0, 9.5, 10.0, 10.1, 10.3, 11.0, 50.0, 9.9, 9.8, 10.05])
    div = np.zeros(10, bool)
    div[6] = True
    meas = {"peak_force": peak, "diverged": div, "tracking_abs": np.arange(10.0), "settling_time": np.ones(10)}
    s = statistics(meas, 10.0, alpha=0.8)
    ok = peak[~div]
    assert s["divergent"] == 1 and s["runs"] == 10
    assert s["peak_max_N"] == 11.0 and s["peak_mean_N"] == pytest.approx(ok.mean())
    assert s["p_exceed_fmax"] == pytest.approx(np.mean(ok > 10.0))
    assert s["p_exceed_1.02fmax"] == pytest.approx(2 / 9)
    # CVaR80 of peak - F_max over 9 runs: the worst 2 (floor(0.8 * 9) = 7 onwards)
    assert s["cvar80_overshoot_N"] == pytest.approx(np.mean([0.3, 1.0]))
    assert s["tracking_iae_mean_Ns"] == pytest.approx(np.mean(np.arange(10.0)[~div]))
    m = statistics(meas, 10.0, mask=np.arange(10) < 3)
    assert m["tracking_runs"] == 3


def test_the_violation_rate_per_stiffness_bin_and_its_bound():
    from fccbf_jax.apps.montecarlo import progress_line, rate_upper_bound, runs_for_rate, violation_by_stiffness

    k = np.array([100.0, 150.0, 1000.0, 1500.0, 1999.0, 2000.0])
    peak = np.array([9.0, 10.5, 9.9, 10.1, np.nan, 9.0])      # NaN: a divergent run counts as above
    res = {"measures": {"c": {"plant_stiffness": k, "peak_force": peak}}, "force_max_N": 10.0,
           "distribution": {"low": 100.0, "high": 2000.0}}
    v = violation_by_stiffness(res, "c", bins=2)
    np.testing.assert_allclose(v["edges_N_per_m"], [100.0, np.sqrt(100.0 * 2000.0), 2000.0])
    assert v["runs"].tolist() == [2, 4] and v["above"].tolist() == [1, 2]
    assert v["upper95"][1] == pytest.approx(rate_upper_bound(2, 4))
    # the rule of three and its exact form
    assert rate_upper_bound(0, 29956) < 1e-4 < rate_upper_bound(0, 29955) and runs_for_rate(1e-4) == 29956
    assert "ETA 10 s" in progress_line(50, 100, 1.0, 5.0) and "first chunk" in progress_line(10, 100, 3.0)


def test_params_file_round_trip_and_errors(tmp_path):
    sc = fj.paper_scenario("experiment")
    p = sc.params["fcscc_ndob"]
    f = tmp_path / "p.json"
    f.write_text(json.dumps({"format": FORMAT, "scenario": "experiment", "params": params_to_dict(p),
                             "controller": config_to_dict(fj.CONTROLLERS["fcscc_ndob"])}))
    q, cfg, _ = load_params(f)
    assert cfg == fj.CONTROLLERS["fcscc_ndob"]
    for a, b in zip(jax.tree_util.tree_leaves(p), jax.tree_util.tree_leaves(q)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b))
    with pytest.raises(ValidationError, match="no such file"):
        load_params(tmp_path / "missing.json")
    (tmp_path / "bad.json").write_text('{"format": "other"}')
    with pytest.raises(ValidationError, match="not a fccbf-jax params file"):
        load_params(tmp_path / "bad.json")
    d = params_to_dict(p)
    d["barrier"]["a"] = 1e4  # b^2 < 4a
    (tmp_path / "c.json").write_text(json.dumps({"format": FORMAT, "params": d, "controller": config_to_dict(cfg)}))
    with pytest.raises(ValidationError, match="complex roots"):
        load_params(tmp_path / "c.json")
    # the robust barrier's choice and margin are saved; a file written before they existed still loads
    robust = fj.CONTROLLERS["fcscc"].replace(barrier="robust", singular_damping=0.05)
    pr = p.replace(barrier=p.barrier.replace(force_margin=jnp.asarray(0.25)))
    (tmp_path / "r.json").write_text(json.dumps({"format": FORMAT, "params": params_to_dict(pr),
                                                 "controller": config_to_dict(robust)}))
    q, cfg, _ = load_params(tmp_path / "r.json")
    assert cfg == robust and float(q.barrier.force_margin) == 0.25
    old = params_to_dict(p)
    del old["barrier"]["force_margin"]
    old_cfg = {k: v for k, v in config_to_dict(cfg).items() if k != "barrier"}
    (tmp_path / "old.json").write_text(json.dumps({"format": FORMAT, "params": old, "controller": old_cfg}))
    q, cfg, _ = load_params(tmp_path / "old.json")
    assert cfg.barrier == "paper" and float(q.barrier.force_margin) == 0.0
    (tmp_path / "u.json").write_text(json.dumps({"format": FORMAT, "params": old,
                                                 "controller": {**old_cfg, "barier": "robust"}}))
    with pytest.raises(ValidationError, match="unknown entries"):
        load_params(tmp_path / "u.json")


def test_belief_modes_and_per_run_noise():
    from fccbf_jax.apps.montecarlo import draw_conditions, evaluate

    d = StiffnessDistribution(100.0, 2000.0)
    fixed = draw_conditions(64, model_stiffness=450.0, surface_offset_std=0.005, bias=0.2, noise_std=0.1)
    assert np.all(np.asarray(fixed.model_stiffness) == 450.0)
    assert fixed.belief_interval == (100.0, 2000.0) and fixed.belief_offset == pytest.approx(0.015)
    assert 0.003 < float(np.std(np.asarray(fixed.surface_offset))) < 0.007
    assert float(np.max(np.abs(np.asarray(fixed.bias)))) <= 0.2
    mis = draw_conditions(64, mismatch=0.2, distribution=d)
    r = np.asarray(mis.model_stiffness) / np.asarray(mis.plant_stiffness)
    assert np.all(np.abs(r - 1) <= 0.2) and np.std(r) > 0.05
    exact = draw_conditions(8)
    np.testing.assert_array_equal(np.asarray(exact.model_stiffness), np.asarray(exact.plant_stiffness))
    for bad, match in ((dict(model_stiffness=450.0, mismatch=0.1), "one belief mode"),
                       (dict(belief_interval=(900.0, 100.0)), "low <= high"),
                       (dict(noise_std=float("nan")), "--noise"), (dict(surface_offset_std=-1.0), "--surface-offset-std"),
                       (dict(law="glue"), "--contact")):
        with pytest.raises(ValidationError, match=match):
            draw_conditions(4, **bad)
    # noise and bias are drawn per run: the measures do not depend on the chunk size
    sc = fj.paper_scenario("experiment")
    cond = draw_conditions(3, model_stiffness=450.0, noise_std=0.5, bias=0.3)
    cfg = fj.CONTROLLERS["fcscc"].replace(barrier="robust")
    m2, _ = evaluate(sc, sc.params["fcscc"], cfg, cond, steps=30, chunk=2)
    m3, _ = evaluate(sc, sc.params["fcscc"], cfg, cond, steps=30, chunk=3)
    for k in ("peak_force", "tracking_abs", "effort"):
        np.testing.assert_allclose(m2[k], m3[k], rtol=1e-12, err_msg=k)
    louder = draw_conditions(3, model_stiffness=450.0, noise_std=2.0, bias=0.3)  # the same compiled chunk
    m4, _ = evaluate(sc, sc.params["fcscc"], cfg, louder, steps=30, chunk=3)
    assert np.all(m4["effort"] != m3["effort"])  # the noise did reach the sensor controller


def test_montecarlo_command_with_a_fixed_belief(tmp_path, capsys):
    out = tmp_path / "mc"
    args = ["montecarlo", "--scenario", "experiment", "--controller", "fcscc", "--barrier", "robust",
            "--model-stiffness", "450", "--noise", "0.1", "--n", "2", "--steps", "300", "--exact-baseline",
            "--out", str(out)]
    assert fccbf_main(args) == 0
    text = (out / "montecarlo.json").read_text()
    res = json.loads(text, parse_constant=lambda c: pytest.fail(f"{c} in montecarlo.json"))
    assert list(res["stats"]) == ["paper", "robust", "paper_told_K"]
    assert res["belief"] == "fixed" and res["model_stiffness_N_per_m"] == 450.0
    assert res["exact"] == {"paper": False, "robust": False, "paper_told_K": True}
    assert res["controller"]["barrier"] == "robust" and res["force_margin_N"] == pytest.approx(0.05)
    md = (out / "montecarlo.md").read_text()
    assert "one fixed stiffness belief of 450 N/m" in md
    assert md.startswith("NOTE: column(s) paper_told_K: the controller is told the TRUE stiffness")  # its first line
    assert res["told_truth"] == md.splitlines()[0]
    runs = np.load(out / "montecarlo_runs.npz")
    np.testing.assert_array_equal(runs["robust/peak_force"], res["per_run"]["robust"]["peak_force"])
    assert (out / "montecarlo_safety.png").stat().st_size > 10_000
    # --from reruns the saved spec, controller and gains: the same runs, to the last bit
    again = tmp_path / "again"
    assert fccbf_main(["montecarlo", "--from", str(out / "montecarlo.json"), "--out", str(again)]) == 0
    res2 = json.loads((again / "montecarlo.json").read_text())
    assert res2["spec"] == res["spec"] and res2["per_run"] == res["per_run"] and res2["options"] == res["options"]
    for extra, match in ((["--from", str(out / "montecarlo.json"), "--noise", "0.2"], "--noise cannot be given"),
                         (["--from", str(tmp_path / "none.json")], "no such file"),
                         (["--from", str(out / "montecarlo.md")], "not a readable montecarlo.json"),
                         (["--target-rate", "1e-4", "--n", "5"], "--n and --target-rate"),
                         (["--target-rate", "2"], "--target-rate")):
        bad = tmp_path / "bad_from"
        assert fccbf_main(["montecarlo", *extra, "--out", str(bad)]) == 2, extra
        err = capsys.readouterr().err
        assert match in err and err.count("\n") == 1, (extra, err)
        assert not bad.exists(), extra
    # bad options: exit 2, a one-line message naming the option, nothing written
    for extra, match in ((["--mismatch", "0.1"], "one belief mode"), (["--belief-k-low", "3000"], "low <= high"),
                         (["--steps", "0"], "steps"), (["--steps", "-5"], "steps"), (["--noise", "nan"], "--noise"),
                         (["--label", "paper"], "--label"), (["--chunk", "0"], "--chunk"),
                         (["--reference", "depth"], "--reference-depth"), (["--bias", "-1"], "bias")):
        bad = tmp_path / ("bad" + str(len(extra[0])) + extra[-1].replace(".", "_"))
        assert fccbf_main(args[:-1] + [str(bad)] + extra) == 2, extra
        err = capsys.readouterr().err
        assert match in err and err.count("\n") == 1, (extra, err)
        assert not bad.exists(), extra


def test_montecarlo_keeps_a_robust_params_files_tuned_margin(tmp_path):
    """A robust params file's margin (what fccbf-tune tuned) is what the
    Monte Carlo runs, unless --force-margin overrides it (it was replaced by
    the default 0.5 x noise before)."""
    p = fj.paper_scenario("experiment").params["fcscc"]
    p = p.replace(barrier=p.barrier.replace(force_margin=jnp.asarray(0.3)))
    f = tmp_path / "robust.json"
    f.write_text(json.dumps({"format": FORMAT, "scenario": "experiment", "params": params_to_dict(p),
                             "controller": config_to_dict(fj.CONTROLLERS["fcscc"].replace(barrier="robust"))}))
    for extra, want in (([], 0.3), (["--force-margin", "0.1"], 0.1)):
        out = tmp_path / f"mc{len(extra)}"
        assert fccbf_main(["montecarlo", "--params", str(f), "--model-stiffness", "450", "--noise", "0.1", "--n", "2",
                           "--steps", "30", "--out", str(out), *extra]) == 0
        assert json.loads((out / "montecarlo.json").read_text())["force_margin_N"] == pytest.approx(want)


def test_a_run_replays_whole_with_its_own_draws(tmp_path, capsys):
    """``--replay I``: run I of a Monte Carlo behind a robot's loop (sensor noise, lost commands) rolled out
    whole, its peak force the one the Monte Carlo measured, to the last bit; ``--from`` reads back a loop
    without a rate limit (JSON writes that infinity as null); a run or column that is not there is refused,
    nothing written."""
    from fccbf_jax.status import COMMAND_DROPPED

    out = tmp_path / "mc"
    args = ["montecarlo", "--scenario", "experiment", "--controller", "fcscc", "--barrier", "paper",
            "--model-stiffness", "450", "--noise", "0.5", "--n", "3", "--steps", "1500", "--actuation-delay", "1",
            "--drop-rate", "0.01", "--out", str(out)]
    assert fccbf_main(args) == 0
    res = json.loads((out / "montecarlo.json").read_text())
    assert res["spec"]["loop"]["torque_rate_limit"] is None
    rep = tmp_path / "rep"
    assert fccbf_main(["montecarlo", "--from", str(out / "montecarlo.json"), "--replay", "1", "--out", str(rep)]) == 0
    z = np.load(rep / "replay_1.npz")
    assert float(z["paper/force_normal"].max()) == res["per_run"]["paper"]["peak_force"][1]
    assert z["paper/force_normal"].shape == (1500,) and np.any(z["paper/status"] & COMMAND_DROPPED)
    assert (rep / "replay_1.png").stat().st_size > 10_000
    capsys.readouterr()
    for extra, match in ((["--replay", "3"], "--replay: accepted range is an integer 0 .. 2"),
                         (["--replay", "0", "--candidate", "robust"], "--candidate: one of paper"),
                         (["--candidate", "paper"], "--candidate: only with --replay")):
        bad = tmp_path / f"bad{len(extra)}{extra[-1]}"
        assert fccbf_main(["montecarlo", "--from", str(out / "montecarlo.json"), *extra, "--out", str(bad)]) == 2
        err = capsys.readouterr().err
        assert match in err and err.count("\n") == 1, (extra, err)
        assert not bad.exists(), extra
