"""fccbf-tune then fccbf-jax montecarlo on its params file, end to end (in its own file so that the
two test workers can run it beside the other heavy files)."""

from __future__ import annotations

import json

from fccbf_jax.apps.cli import main as fccbf_main
from fccbf_jax.apps.params_io import FORMAT
from tuning.cli import main as tune_main


def test_fccbf_tune_then_montecarlo_commands(tmp_path, capsys):
    out = tmp_path / "tune"
    args = ["--out", str(out), "--scenario", "simulation", "--horizon", "300", "--batch", "2", "--steps", "2",
            "--holdout", "3", "--quiet", "--singular-damping", "0", "--optimizer", "adam"]  # = test_tuning.py's problem
    assert tune_main(args) == 0
    doc = json.loads((out / "tuned_params.json").read_text())
    assert doc["format"] == FORMAT and len(doc["history"]) == 2
    assert set(doc["heldout"]["stats"]) == {"paper", "tuned", "random_search"}
    assert doc["initial"]["barrier"]["a"] == 300.0 and doc["params"] != doc["initial"]
    for name in ("loss.png", "heldout.png", "forces_before_after.png", "heldout.md", "checkpoint.npz"):
        assert (out / name).stat().st_size > 100, name
    # never overwrites without asking; resume continues from the checkpoint
    before = (out / "tuned_params.json").stat().st_mtime_ns
    assert tune_main(args) == 2
    assert "not empty" in capsys.readouterr().err
    assert (out / "tuned_params.json").stat().st_mtime_ns == before
    more = list(args)
    more[more.index("--steps") + 1] = "3"
    assert tune_main(more + ["--resume"]) == 0
    assert len(json.loads((out / "tuned_params.json").read_text())["history"]) == 3

    mc = tmp_path / "mc"
    assert fccbf_main(["montecarlo", "--params", str(out / "tuned_params.json"), "--n", "3", "--steps", "300",
                       "--out", str(mc)]) == 0
    res = json.loads((mc / "montecarlo.json").read_text())
    assert set(res["stats"]) == {"paper", "tuned"}
    assert res["stats"]["paper"]["runs"] == 3 and "tracking_iae_mean_Ns" in res["stats"]["tuned"]
    assert len(res["per_run"]["tuned"]["peak_force"]) == 3
    assert (mc / "montecarlo.png").stat().st_size > 10_000
    assert "| divergent runs |" in (mc / "montecarlo.md").read_text()
    assert fccbf_main(["montecarlo", "--params", str(tmp_path / "nope.json"), "--out", str(tmp_path / "x")]) == 2
    assert "no such file" in capsys.readouterr().err
