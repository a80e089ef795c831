"""The documentation site builds (``mkdocs build --strict``) and its code examples run.

Every ```python block of ``docs/*.md`` is listed in ``BLOCKS``: run in the default suite, run in the
extended one (``python -m pytest -m extended``: it builds C or tunes), or not run, with the reason (a
fragment that names what its page defines in prose). A block added to a page without an entry here fails
``test_every_docs_example_is_listed``. The README's example is ``tests/test_readme.py``'s, the own-plant
example of ``docs/library.md`` is ``tests/test_plant.py``'s.
"""

from __future__ import annotations

import os
import pathlib
import re
import subprocess
import sys

import numpy as np
import pytest

ROOT = pathlib.Path(__file__).parents[1]
DOCS = ROOT / "docs"

#: (page, index of its python block) -> "default" | "extended" | a reason it is not run here
BLOCKS = {
    ("library.md", 0): "its first call is tests/test_rollout.py::test_simulate_takes_a_scenario_whole's",
    ("library.md", 1): "a fragment: the init/step pair in a user's loop (ts, ref, measured_force are theirs)",
    ("library.md", 2): "extended",
    ("library.md", 3): "run by tests/test_plant.py::test_the_docs_plant_example_runs",
    ("library.md", 4): "a fragment: the real-time controller's calls (q, qd, force are the robot's)",
    ("real_loop.md", 0): "default",
    ("realtime.md", 0): "extended",
    ("realtime.md", 1): "a fragment: the exported loader, in a process without fccbf_jax (tests/test_realtime.py)",
    ("realtime.md", 2): "extended",
}


def _blocks(page: str) -> list[str]:
    return re.findall(r"```python\n(.*?)```", (DOCS / page).read_text(), re.S)


class _Ticks:
    """``while running:`` for three samples."""

    def __init__(self, n=3):
        self.n = n

    def __bool__(self):
        self.n -= 1
        return self.n >= 0


def _namespace():
    """What the real-time page's loop names in prose: the robot's joint state and force, new gains."""
    import fccbf_jax as fj

    sc = fj.paper_scenario("simulation")
    return {"q": np.asarray(sc.q0), "qd": np.zeros(6), "force": np.zeros(3), "running": _Ticks(),
            "new_params": sc.params["fcscc_ndob"]}


def test_every_docs_example_is_listed():
    found = {(p.name, i) for p in DOCS.glob("*.md") for i in range(len(_blocks(p.name)))}
    assert found == set(BLOCKS), f"list these python blocks in BLOCKS: {sorted(found ^ set(BLOCKS))}"


def test_the_documentation_site_builds(tmp_path):
    """``mkdocs build --strict``: every page in the nav, every link and anchor found, the API pages from
    the docstrings."""
    run = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "-q", "-d", str(tmp_path / "site")],
                         cwd=ROOT, capture_output=True, text=True, timeout=600,
                         env={**os.environ, "NO_MKDOCS_2_WARNING": "1"})
    assert run.returncode == 0, run.stdout + run.stderr
    assert (tmp_path / "site" / "api" / "index.html").read_text().count("ControllerConfig") > 3


def _run_page(page: str, which: str, capsys, ns=None):
    ns = {} if ns is None else ns
    for i, block in enumerate(_blocks(page)):
        if BLOCKS[(page, i)] == which:
            exec(compile(block, f"docs/{page} (block {i})", "exec"), ns)
    return ns, capsys.readouterr().out


def test_the_loop_page_example_runs(capsys):
    """docs/real_loop.md: NDOB-FCSCC told its one-sample delay, behind it: below F_max, finite."""
    _, out = _run_page("real_loop.md", "default", capsys)
    peak, bits = out.split(" ", 1)
    assert float(peak) <= 50.0 * (1 + 1e-3) and "NONFINITE" not in bits


@pytest.mark.extended
def test_the_real_time_page_example_runs(capsys, tmp_path, monkeypatch):
    """docs/realtime.md: the compiled step and the generated C step, three samples each."""
    monkeypatch.chdir(tmp_path)
    ns, _ = _run_page("realtime.md", "extended", capsys, _namespace())
    assert np.all(np.isfinite(np.asarray(ns["out"])))


@pytest.mark.extended
def test_the_tuning_example_runs(capsys):
    """docs/library.md: 20 steps of the tuner from Python."""
    ns, _ = _run_page("library.md", "extended", capsys)
    assert ns["gains"].barrier.a.shape == ()


def test_the_generated_tables_are_those_of_their_results_files():
    """Every block of ``docs/*.md`` marked ``<!-- table: NAME ... -->`` is what ``benchmarks.doc_tables``
    renders from the results files today (``python -m benchmarks.doc_tables update`` rewrites them), and
    the pages hold every table it knows."""
    sys.path.insert(0, str(ROOT))
    try:
        from benchmarks import doc_tables
    finally:
        sys.path.remove(str(ROOT))
    assert doc_tables.check() == []
    used = {name for page in doc_tables.pages() for name, _, _ in doc_tables.blocks(page.read_text())}
    assert used == set(doc_tables.TABLES)
    with pytest.raises(ValueError, match="has no"):
        doc_tables.blocks("<!-- table: gpu-h200 (python -m benchmarks.doc_tables update) -->\n| a |")


def test_every_measured_figure_in_prose_names_its_source(tmp_path, monkeypatch):
    """No paragraph of the docs (the changelog aside) holds a measured-looking figure without naming its
    results file, a generated table or the test that measures it, or being marked ``<!-- stated -->``
    (``python -m benchmarks.doc_tables prose`` lists them); no image names no results file; and the check
    sees such a paragraph."""
    sys.path.insert(0, str(ROOT))
    try:
        from benchmarks import doc_tables
    finally:
        sys.path.remove(str(ROOT))
    assert doc_tables.unbacked_prose() == []
    assert doc_tables.unbacked_images() == []
    page = tmp_path / "docs" / "page.md"
    page.parent.mkdir()
    page.write_text("A run took 12.5 s here.\n\n<!-- stated -->\nF_max is 10 N.\n\n"
                    "Its peak was 9.9 N (`benchmarks/results/x.json`).\n\nThe caption, 50 N:\n\n"
                    "<!-- table: safety (python -m benchmarks.doc_tables update) -->\n<!-- end table -->\n")
    monkeypatch.setattr(doc_tables, "ROOT", tmp_path)
    monkeypatch.setattr(doc_tables, "pages", lambda: [page])
    assert doc_tables.unbacked_prose() == [("docs/page.md", 1, "A run took 12.5 s here.")]
