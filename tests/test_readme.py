"""The README's promises: its Python blocks run, and its two commands are the real ones.

Every ```python block of README.md is executed on its own, in a fresh namespace whose
``__name__`` is ``"__main__"`` (as when the block is saved as a script and run), inside a
temporary working directory, in the order of the README.  Blocks are self-contained: none
may use a name defined by an earlier block.
"""

from __future__ import annotations

import re
import tempfile
import traceback
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
CI_RUN = ROOT / ".ci" / "run"

FENCE = re.compile(r"^```python[ \t]*\n(.*?)^```[ \t]*$", re.MULTILINE | re.DOTALL)


def python_blocks(text: str) -> list[tuple[int, str]]:
    """(line number, code) of every ```python fenced block of a Markdown text."""
    return [(text.count("\n", 0, m.start()) + 2, m.group(1)) for m in FENCE.finditer(text)]


def first_line(code: str) -> str:
    return next((ln.strip() for ln in code.splitlines() if ln.strip()), "<empty block>")


def test_python_blocks_are_found():
    blocks = python_blocks("text\n```python\nx = 1\n```\n```bash\nls\n```\n```python\ny = 2\n```\n")
    assert [code for _, code in blocks] == ["x = 1\n", "y = 2\n"]
    assert [line for line, _ in blocks] == [3, 9]
    assert python_blocks(README.read_text(encoding="utf-8")), "README.md has no python block"


@pytest.mark.slow
def test_readme_python_blocks_run(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))  # tempfile.mkdtemp() lands here
    for line, code in python_blocks(README.read_text(encoding="utf-8")):
        namespace = {"__name__": "__main__", "__file__": str(tmp_path / "readme_block.py")}
        try:
            exec(compile(code, f"README.md:{line}", "exec"), namespace)
        except Exception:
            pytest.fail(f"README.md block at line {line} ({first_line(code)!r}) raised:\n"
                        f"{traceback.format_exc()}", pytrace=False)


def test_readme_has_the_two_commands():
    text = README.read_text(encoding="utf-8")
    for command in ("make demo", "make test"):
        assert re.search(rf"^{command}\b", text, re.MULTILINE), f"README.md lacks {command!r}"


def test_ci_runs_make_test():
    lines = [ln.split("#", 1)[0].strip() for ln in CI_RUN.read_text(encoding="utf-8").splitlines()]
    assert "make test" in lines, f"{CI_RUN} does not call 'make test'"
