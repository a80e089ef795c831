"""Bad input is a ValidationError naming the entry (issue 15's cases that are
done): configurations, scenarios, rollout arguments, params files, tuning
checkpoints, and the Monte Carlo's observer-gain check."""

import json

import jax.numpy as jnp
import numpy as np
import pytest

import fccbf_jax as fj
from conftest import RUN, installed, needs_erd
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
                   config=cfg, steps=5, engine="vmap")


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
    from fccbf_tuning.optimize import load_checkpoint

    f = tmp_path / "checkpoint.npz"
    f.write_bytes(content)
    with pytest.raises(fj.ValidationError, match="not a readable fccbf-tune checkpoint"):
        load_checkpoint(f, {"poles": jnp.zeros(2)}, ())


# -- issue 26: every refusal up front, one --out per run, strict params files, URDF faults -----------------------

import errno  # noqa: E402
import os  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402

from fccbf_jax.files import OutputFolder  # noqa: E402




def _refused(argv, match, tmp_path, capsys, cli=None):
    out = tmp_path / "out"
    if cli is None:
        cli = fccbf_main
    assert cli([*argv, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "error:" in err and len(err.strip().splitlines()) == 1, err
    import re

    assert re.search(match, err), err
    assert not out.exists()          # nothing created
    return err


@pytest.mark.parametrize("argv, match", [
    (["montecarlo", "--barrier", "paper", "--force-margin", "-5"], "--force-margin: only the robust barrier"),
    (["montecarlo", "--barrier", "paper", "--belief-k-low", "50"], "--belief-k-low: only the robust barrier"),
    (["montecarlo", "--params", ""], "--params: empty path"),
    (["montecarlo", "--n", "100000000000000"], r"--n \(runs\): accepted range"),
    (["montecarlo", "--seed", "100000000000000000000000"], "--seed: accepted range"),
    (["montecarlo", "--singular-damping", "inf"], "--singular-damping: accepted range"),
    (["montecarlo", "--surface-offset-std", "1e308"], r"--surface-offset-std \(m\): accepted range"),
    (["montecarlo", "--k-high", "1e308"], "--k-low/--k-high"),
    (["reproduce", "--robot", "panda", "--tool", "panda_link3"], "at least 6 joints"),
    (["mjx", "--steps", "0"], "--steps"),
])
def test_commands_refuse_before_anything_is_created(argv, match, tmp_path, capsys):
    if "panda" in argv and not installed("example-robot-data"):
        pytest.skip("needs example-robot-data")
    if argv[0] == "mjx":
        pytest.importorskip("mujoco")
    _refused(argv, match, tmp_path, capsys)


@pytest.mark.parametrize("argv, match", [
    (["--lr", "inf"], "--lr"), (["--clip", "inf"], "--clip"), (["--max-delta", "-1"], "--max-delta"),
    (["--steps", "-3"], "--steps"), (["--budget", "0"], "--budget"), (["--checkpoint-every", "0"], "--checkpoint-every"),
    (["--checkpoint-every", "-1"], "--checkpoint-every"), (["--holdout", "-1"], "--holdout"),
    (["--heldout-model-stiffness", "0"], "--heldout-model-stiffness"), (["--k-high", "1e308"], "--k-low/--k-high"),
    (["--resume"], "--resume: no checkpoint.npz"), (["--robot", "arm.urdf"], "URDF file not found"),
])
def test_fccbf_tune_refuses_before_compiling(argv, match, tmp_path, capsys):
    from fccbf_tuning.cli import main as tune_main

    _refused(argv, match, tmp_path, capsys, cli=tune_main)


def test_a_corrupt_resume_checkpoint_is_refused_before_compiling(tmp_path, capsys):
    from fccbf_tuning.cli import main as tune_main

    out = tmp_path / "tune"
    out.mkdir()
    (out / "checkpoint.npz").write_bytes(b"PK\x03\x04 truncated")
    assert tune_main(["--resume", "--out", str(out)]) == 2
    assert "not a readable fccbf-tune checkpoint" in capsys.readouterr().err
    assert sorted(os.listdir(out)) == ["checkpoint.npz"]


def test_benchmarks_refuse_a_bad_batch_list(tmp_path, capsys):
    from benchmarks.bench import main as bench_main

    _refused(["--batches", "abc"], "--batches: expected a comma-separated list", tmp_path, capsys, cli=bench_main)


def test_one_run_per_output_folder(tmp_path):
    """A second claim of a folder in use is refused at once, in this process and from another one; a run that
    fails removes the folder it created (but what ``keep`` names), and a folder that existed keeps its files."""
    out = tmp_path / "run"
    with OutputFolder(out, False):
        with pytest.raises(FileExistsError, match="another run is writing into this folder"):
            OutputFolder(out, True)
        script = (f"from fccbf_jax.files import OutputFolder\ntry:\n    OutputFolder({str(out)!r}, True)\n"
                  "except FileExistsError as e:\n    print('refused', e)\n")
        res = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
        assert res.stdout.startswith("refused"), res.stdout + res.stderr
    with OutputFolder(out, True):
        pass                                      # released: a later run may claim it
    with pytest.raises(OSError, match="No space"):
        with OutputFolder(tmp_path / "fails", False, keep=("checkpoint.npz",)) as o:
            (o / "results.json").write_text("{}")
            (o / "checkpoint.npz").write_bytes(b"x")
            raise OSError(errno.ENOSPC, "No space left on device")
    assert sorted(os.listdir(tmp_path / "fails")) == ["checkpoint.npz"]
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("a user's file")
    with pytest.raises(RuntimeError):
        with OutputFolder(mine, True):
            raise RuntimeError("crashed")
    assert (mine / "notes.txt").read_text() == "a user's file"
    with pytest.raises(OSError, match="MiB free on its disk"):
        OutputFolder(tmp_path / "big", False, need_bytes=1 << 62)
    assert not (tmp_path / "big").exists()


@pytest.mark.parametrize("fault, match", [
    ("dangling", "symbolic link to nothing"), ("loop", "symbolic link that cannot be used"), ("empty", "empty path"),
])
def test_bad_output_paths_are_one_line_messages(tmp_path, fault, match):
    if fault == "dangling":
        out = tmp_path / "link"
        out.symlink_to(tmp_path / "nowhere")
    elif fault == "loop":
        (tmp_path / "a").symlink_to(tmp_path / "b")
        (tmp_path / "b").symlink_to(tmp_path / "a")
        out = tmp_path / "a" / "sub"
    else:
        out = ""
    with pytest.raises(FileExistsError, match=match):
        OutputFolder(out, False)


@pytest.mark.parametrize("content, match", [
    (bytes(range(256)) * 4, "not a text file"),
    ('{"format": "fccbf-jax/params", "params": {"barrier": {"a": ' + "1" * 400 + "}}}", "expected finite numbers"),
    ("[" * 100_000 + "]" * 100_000, "nested too deeply|not a fccbf-jax params file|not valid JSON"),
])
def test_params_files_that_are_not_params_files(tmp_path, good_doc, content, match):
    f = tmp_path / "p.json"
    if isinstance(content, bytes):
        f.write_bytes(content)
    else:
        if '"a": 1111' in content:    # a good document whose a is an integer too large for a float
            doc = json.loads(json.dumps(good_doc))
            text = json.dumps(doc).replace('"a": 300.0', '"a": ' + "1" * 400).replace('"a": 237.0', '"a": ' + "1" * 400)
            content = text
        f.write_text(content)
    with pytest.raises(fj.ValidationError, match=match):
        load_params(f)


@pytest.mark.parametrize("path, value, match", [
    (("params", "barrier", "a"), "300", r"params.barrier.a: expected numbers \(JSON numbers"),
    (("params", "observer", "gain"), [True] * 6, "params.observer.gain: expected numbers"),
    (("params", "barrier", "a"), None, "params.barrier.a: expected numbers"),
    (("controller", "safety_filter"), "no", "controller.safety_filter: expected true or false"),
    (("controller", "singular_damping"), "0.05", "controller.singular_damping: expected a number"),
    (("controller", "singular_damping"), float("inf"), "singular_damping: expected a finite number"),
    (("version",), 99, "version 99 is not one this fccbf-jax reads"),
    (("robot",), 7, "robot: expected a name"),
])
def test_params_files_are_strictly_typed(tmp_path, good_doc, path, value, match):
    f = tmp_path / "p.json"
    f.write_text(json.dumps(_bad(good_doc, path, value)))
    with pytest.raises(fj.ValidationError, match=match):
        load_params(f)


def test_params_paths_that_are_not_files(tmp_path):
    (tmp_path / "loop1").symlink_to(tmp_path / "loop2")
    (tmp_path / "loop2").symlink_to(tmp_path / "loop1")
    for path, match in ((tmp_path, "is a folder"), (tmp_path / "loop1", "cannot be read|no such file"),
                        ("", "empty path")):
        with pytest.raises(fj.ValidationError, match=match):
            load_params(path)


def test_a_params_file_for_another_arm_is_not_run_on_this_one(tmp_path, good_doc, capsys):
    doc = dict(good_doc, robot="panda")
    f = tmp_path / "panda.json"
    f.write_text(json.dumps(doc))
    _refused(["montecarlo", "--params", str(f), "--robot", "puma560", "--n", "2"], "was tuned for 'panda'",
             tmp_path, capsys)


_URDF = """<robot name="r">{links}{joints}</robot>"""


def _chain_urdf(mass="1.0", ixx="0.01", n=6):
    links = "".join(f'<link name="l{i}"><inertial><mass value="{mass if i == 3 else 1.0}"/>'
                    f'<inertia ixx="{ixx if i == 3 else 0.01}" iyy="0.01" izz="0.01" ixy="0" ixz="0" iyz="0"/>'
                    "</inertial></link>" for i in range(n + 1))
    joints = "".join(f'<joint name="j{i}" type="revolute"><parent link="l{i}"/><child link="l{i + 1}"/>'
                     f'<origin xyz="0 0 0.1"/><axis xyz="{"0 0 1" if i % 2 == 0 else "0 1 0"}"/>'
                     '<limit lower="-3" upper="3" effort="10" velocity="1"/></joint>' for i in range(n))
    return _URDF.format(links=links, joints=joints)


@pytest.mark.parametrize("kw, match", [
    (dict(mass="-1"), r"link 'l3' mass value='-1': accepted range is >= 0"),
    (dict(mass="nan"), "link 'l3' mass value='nan': expected a finite number"),
    (dict(mass="heavy"), "link 'l3' mass value='heavy' is not a number"),
    (dict(ixx="-5"), "link 'l3' inertia is not positive semi-definite"),
])
def test_urdf_numbers_are_checked(tmp_path, kw, match):
    from fccbf_jax.robots.urdf import load_urdf

    f = tmp_path / "r.urdf"
    f.write_text(_chain_urdf(**kw))
    with pytest.raises(fj.ValidationError, match=match):
        load_urdf(f, "l6")
    assert load_urdf(_write_text(tmp_path / "ok.urdf", _chain_urdf()), "l6").n_joints == 6


def test_an_arm_without_mass_is_refused_not_singular(tmp_path):
    from fccbf_jax.robots.urdf import load_urdf

    massless = _chain_urdf().replace('<mass value="1.0"/>', '<mass value="0"/>').replace('ixx="0.01" iyy="0.01" izz="0.01"',
                                                                                       'ixx="0" iyy="0" izz="0"')
    tree = load_urdf(_write_text(tmp_path / "m.urdf", massless), "l6")
    with pytest.raises(fj.ValidationError, match="inertia is singular|inverse kinematics"):
        fj.paper_scenario("simulation", robot=tree)


def _write_text(path, text):
    path.write_text(text)
    return path


def test_urdf_files_that_are_not_urdfs(tmp_path):
    from fccbf_jax.robots.urdf import load_urdf

    binary = tmp_path / "b.urdf"
    binary.write_bytes(bytes(range(256)) * 8)
    for path, match in ((binary, "not a text file"), (tmp_path, "is a folder"), (tmp_path / "none.urdf", "not found")):
        with pytest.raises(fj.ValidationError, match=match):
            load_urdf(path, "tool")


@needs_erd
@pytest.mark.parametrize("locked", [1, 2])
def test_a_panda_with_locked_joints_gets_its_start_pose_or_a_message(tmp_path, locked):
    """A Panda URDF with its last one or two joints fixed: the start pose is found from the packaged seed's
    first joints (6 joints) or refused for too few joints (5), never a traceback."""
    from fccbf_jax.robots.registry import urdf_path
    from fccbf_jax.robots.urdf import load_urdf

    text = open(urdf_path("panda"), encoding="utf-8").read()
    for j in range(8 - locked, 8):
        text = text.replace(f'<joint name="panda_joint{j}" type="revolute">', f'<joint name="panda_joint{j}" type="fixed">')
    f = _write_text(tmp_path / "panda_locked.urdf", text)
    tree = load_urdf(f, "panda_hand_tcp", name="panda")
    assert tree.n_joints == 7 - locked
    if tree.n_joints < 6:
        with pytest.raises(fj.ValidationError, match="at least 6 joints"):
            fj.paper_scenario("simulation", robot=tree)
    else:
        try:
            sc = fj.paper_scenario("simulation", robot=tree)
        except fj.ValidationError as exc:
            assert "inverse kinematics" in str(exc)
        else:
            assert sc.q0.shape == (6,)


def test_rotation_error_resolves_small_angles_in_float32():
    """The inverse kinematics' rotation error (atan2, not arccos) keeps a 1e-4 rad error in float32."""
    from fccbf_jax.robots.ik import rotation_error

    a = 1e-4
    r = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]], np.float32)
    e = rotation_error(np.eye(3, dtype=np.float32), r)
    np.testing.assert_allclose(e, [0, 0, -a], rtol=1e-3, atol=1e-7)


@needs_erd
def test_the_panda_start_pose_in_float32():
    """``reproduce --robot panda --dtype float32``'s scenario (x64 off, so JAX computes the inverse kinematics
    in float32): found to float32's precision, not refused."""
    script = ("import jax; jax.config.update('jax_enable_x64', False)\nimport jax.numpy as jnp\nimport fccbf_jax as fj\n"
              "sc = fj.paper_scenario('simulation', dtype=jnp.float32, robot='panda')\nprint(sc.q0.dtype, sc.q0.shape)\n")
    res = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    assert res.stdout.split() == ["float32", "(7,)"]


def test_mjx_names_the_urdf_fault(tmp_path, capsys):
    pytest.importorskip("mujoco")
    f = _write_text(tmp_path / "bad.urdf", _chain_urdf(mass="-1"))
    err = _refused(["mjx", "--robot", str(f), "--tool", "l6"], "mass", tmp_path, capsys)
    assert "bad.urdf" in err or "l3" in err
    assert "writing" not in capsys.readouterr().out


def test_mjx_arm_takes_the_robust_barrier(monkeypatch, tmp_path, capsys):
    """``mjx --robot NAME --barrier robust`` hands the barrier to the arm's run (it used to run the paper's)."""
    pytest.importorskip("mujoco")
    from fccbf_jax.apps import reproduce_mjx

    seen = {}
    monkeypatch.setattr(reproduce_mjx, "check_mjx_arm", lambda robot, tool=None: None)
    monkeypatch.setattr(reproduce_mjx, "run_mjx_arm", lambda *a, **k: seen.update(k))
    assert fccbf_main(["mjx", "--robot", "ur5", "--barrier", "robust", "--steps", "10", "--out",
                       str(tmp_path / "m")]) == 0
    assert seen["barrier"] == "robust"
