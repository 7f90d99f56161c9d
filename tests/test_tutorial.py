"""docs/tutorial.md cannot rot: its ```python blocks run, in order, in one namespace."""

import re
from pathlib import Path

import pytest

TUTORIAL = Path(__file__).resolve().parents[1] / "docs" / "tutorial.md"
BLOCKS = re.findall(r"^```python\n(.*?)^```", TUTORIAL.read_text(), flags=re.S | re.M)


def test_the_tutorial_has_code():
    assert len(BLOCKS) >= 5


@pytest.mark.slow
@pytest.mark.study
def test_the_tutorial_runs(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    namespace: dict = {"__name__": "tutorial"}
    for i, block in enumerate(BLOCKS, 1):
        try:
            exec(compile(block, f"{TUTORIAL.name}, block {i}", "exec"), namespace)
        except Exception as exc:  # name the block that broke
            raise AssertionError(f"docs/tutorial.md block {i} fails: {type(exc).__name__}: {exc}") from exc
    out = capsys.readouterr().out
    assert "completed" in out
