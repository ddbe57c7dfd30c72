"""The README's quick start is what CI runs."""

from __future__ import annotations

import re

from conftest import REPO


def _quick_start() -> list[str]:
    text = (REPO / "README.md").read_text()
    block = re.search(r"## Quick start.*?```sh\n(.*?)```", text, re.S)
    assert block, "README.md has no quick-start code block"
    return [line for line in block.group(1).splitlines() if line.strip()]


def test_quick_start_is_two_lines_and_ci_runs_the_test_line():
    lines = _quick_start()
    assert len(lines) == 2
    assert "pytest" in lines[1] and "pytest" not in lines[0]
    ci = [line for line in (REPO / ".ci" / "run").read_text().splitlines()
          if line.strip() and not line.startswith("#") and not line.startswith(("set ", "cd "))]
    assert ci == [lines[1]]
