"""The README's API example runs."""

import pathlib
import re


def test_readme_example_runs(sim, capsys):
    text = (pathlib.Path(__file__).parents[1] / "README.md").read_text()
    block = re.findall(r"```python\n(.*?)```", text, re.S)[0]
    exec(compile(block, "README.md", "exec"), {})
    out = capsys.readouterr().out.split("\n")
    assert float(out[0]) <= 50.0 + 1e-4
    paper, robust = (float(line.split()[1]) for line in out[1:3])
    assert out[1].startswith("paper") and paper > 75.0
    assert out[2].startswith("robust") and 45.0 < robust <= 50.0 * 1.002
