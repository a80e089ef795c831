import json
from pathlib import Path

import pytest

from fccbf_jax.apps.cli import main


@pytest.mark.slow
def test_reproduce_writes_summary_and_figures_and_never_overwrites(tmp_path, capsys, sim):
    out = tmp_path / "rep"
    assert main(["reproduce", "--scenario", "simulation", "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary) == {"impedance", "fcscc", "fcscc_ndob"}
    for entry in summary.values():
        assert set(entry) >= {"peak_force_N", "final_force_N", "max_violation_N", "settling_time_s",
                              "max_tangential_drift_m"}
    assert summary["impedance"]["peak_force_N"] > 80
    assert summary["fcscc"]["max_violation_N"] < 1e-4
    for name in ("fig4a_force.png", "fig4b_position.png", "fig5_control.png", "metric_comparison.png"):
        assert (out / name).stat().st_size > 10_000
    printed = capsys.readouterr().out
    assert "| fcscc |" in printed
    assert printed.startswith("NOTE: the paper's set-up: the controller is told the TRUE stiffness")
    # a second run into the same folder is refused and leaves the files alone
    before = (out / "summary.json").stat().st_mtime_ns
    assert main(["reproduce", "--scenario", "simulation", "--out", str(out)]) == 2
    assert "not empty" in capsys.readouterr().err
    assert (out / "summary.json").stat().st_mtime_ns == before
    assert main(["reproduce", "--scenario", "simulation", "--out", str(out), "--force"]) == 0


def test_reproduce_checks_every_output_folder_before_writing(tmp_path, capsys):
    out = tmp_path / "all"
    (out / "experiment").mkdir(parents=True)
    (out / "experiment" / "mine.txt").write_text("a user's file")
    assert main(["reproduce", "--scenario", "all", "--out", str(out)]) == 2
    assert "not empty" in capsys.readouterr().err
    assert not (out / "simulation").exists()  # nothing was written for the first scenario either
    assert (out / "experiment" / "mine.txt").read_text() == "a user's file"
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert main(["reproduce", "--out", str(blocker / "sub")]) == 2
    assert "is a file" in capsys.readouterr().err
    assert main(["reproduce", "--barrier", "robust", "--k-interval", "900", "100", "--out", str(tmp_path / "k")]) == 2
    assert "--k-interval" in capsys.readouterr().err
    assert main(["reproduce", "--k-interval", "100", "900", "--out", str(tmp_path / "k")]) == 2
    assert "--barrier robust" in capsys.readouterr().err
    assert not (tmp_path / "k").exists()


def test_atomic_write_survives_a_killed_writer(tmp_path):
    """SIGKILL a process in the middle of rewriting a file: the file is the old
    version or a complete new one, never a part of one."""
    import os
    import signal
    import subprocess
    import sys
    import time

    target = tmp_path / "big.json"
    old = b"o" * 1000
    target.write_bytes(old)
    code = (
        "import sys; from fccbf_jax.files import write_bytes_atomic\n"
        "data = b'n' * (64 << 20)\n"
        "print('go', flush=True)\n"
        "while True: write_bytes_atomic(sys.argv[1], data)\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", code, str(target)], stdout=subprocess.PIPE)
    assert proc.stdout.readline().strip() == b"go"
    time.sleep(0.5)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    got = target.read_bytes()
    assert got == old or got == b"n" * (64 << 20), len(got)


@pytest.mark.parametrize("command", ["reproduce", "montecarlo", "tune", "tune-resume"])
def test_a_read_only_out_is_refused_before_any_computing(tmp_path, capsys, monkeypatch, command):
    """Root (CI) bypasses file permissions, so ``os.access`` is what the check consults: here it says no."""
    import time

    import fccbf_jax.files as files
    from fccbf_tuning.cli import main as tune_main

    out = tmp_path / "ro"
    out.mkdir()
    if command == "tune-resume":
        (out / "checkpoint.npz").write_bytes(b"")
    real_access = files.os.access
    monkeypatch.setattr(files.os, "access", lambda p, mode: False if Path(p) == out else real_access(p, mode))
    t0 = time.perf_counter()
    if command == "reproduce":
        rc = main(["reproduce", "--out", str(out)])
    elif command == "montecarlo":
        rc = main(["montecarlo", "--n", "4", "--out", str(out)])
    else:
        rc = tune_main(["--steps", "1", "--horizon", "50", "--out", str(out)]
                       + (["--resume"] if command == "tune-resume" else []))
    assert rc == 2
    assert "not writable" in capsys.readouterr().err
    assert time.perf_counter() - t0 < 20  # refused up front, not after the run
    assert sorted(p.name for p in out.iterdir()) == (["checkpoint.npz"] if command == "tune-resume" else [])
