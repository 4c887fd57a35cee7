"""Every Python block of README.md runs as written, each on its own (a fresh namespace).

A reader copies one block into a fresh interpreter, so each block is run in
an empty namespace and must carry its own imports.  The blocks are short; the
on-orbit one renders 12 frames (about 10 s on one core).
"""

from __future__ import annotations

import contextlib
import io
import re
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"
BLOCKS = re.findall(r"^```python\n(.*?)^```", README.read_text(encoding="utf-8"), re.S | re.M)


def test_readme_has_python_blocks():
    # The extraction itself: the README's three examples (a change of fence
    # style must not silently leave nothing to run).
    assert len(BLOCKS) >= 3


@pytest.mark.parametrize("index", range(len(BLOCKS)), ids=lambda i: f"block{i + 1}")
def test_readme_block_runs(index):
    out = io.StringIO()
    code = compile(BLOCKS[index], f"README.md python block {index + 1}", "exec")
    with contextlib.redirect_stdout(out):
        exec(code, {"__name__": "__readme__"})
    # Every block shows its reader a result.
    assert out.getvalue().strip(), f"README block {index + 1} printed nothing"
