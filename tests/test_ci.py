"""CI runs what the README says, and that includes the slow tests: addopts leaves them out of a
plain `pytest`, so a CI that ran only the default suite never ran them."""
from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _pytest_runs(text: str) -> list[str]:
    return [" ".join(m.split()) for m in re.findall(r"\.venv/bin/python -m pytest([^\n&]*)", text)]


def test_ci_runs_the_fast_suite_then_the_slow_tests_as_the_readme_says():
    ci = [line for line in (ROOT / ".ci" / "run").read_text().splitlines()
          if not line.lstrip().startswith("#")]
    runs = _pytest_runs("\n".join(ci))
    assert runs == ["-q", "-q -m slow"], runs
    readme = (ROOT / "README.md").read_text()
    block = readme[readme.index("# set up and run the tests"):]
    assert _pytest_runs(block.split("```")[0]) == runs
