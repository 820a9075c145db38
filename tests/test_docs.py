"""Every code block in README.md and docs/*.md runs as written, so the documentation cannot rot.

Blocks run in order, one temporary folder per page (a later block may use what an earlier one
wrote). ``python`` blocks run as scripts; ``bash``/``console``/``sh`` blocks run line by line in
bash (``$ `` prompts and comments are stripped). Two kinds of line are documented but not run,
because this very test suite is what they run: ``make demo`` / ``make test`` (the quick start,
which ``.ci/run`` itself executes) and ``pip install`` lines (the package is installed already).
Blocks fenced as ``text`` are output, not code.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
FENCE = re.compile(r"^```([\w-]*)[^\n]*\n(.*?)^```", re.S | re.M)
SHELL = {"bash", "sh", "console", "shell"}
NOT_RUN = re.compile(
    r"^(make (demo|test)\b|pip install\b|python -m pip install\b|git clone\b|cd rebar-env\b)"
)


def blocks(page: Path) -> list[tuple[str, str]]:
    """The ``(language, code)`` blocks of a page that run."""
    return [
        (lang, code)
        for lang, code in FENCE.findall(page.read_text())
        if lang == "python" or lang in SHELL
    ]


def shell_script(code: str) -> str:
    """The runnable lines of a shell block (prompts stripped, quick-start lines skipped)."""
    lines = []
    for raw in code.replace("\\\n", " ").splitlines():
        line = raw.strip()
        if line.startswith("$ "):
            line = line[2:]
        if not line or line.startswith("#") or NOT_RUN.match(line):
            continue
        lines.append(line)
    return "set -euo pipefail\n" + "\n".join(lines) + "\n"


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PATH"] = str(Path(sys.executable).parent) + os.pathsep + env.get("PATH", "")
    env.setdefault("SDL_VIDEODRIVER", "dummy")
    env["MPLBACKEND"] = "Agg"
    return env


@pytest.mark.slow
@pytest.mark.parametrize("page", PAGES, ids=[p.name for p in PAGES])
def test_code_blocks_run(page: Path, tmp_path: Path) -> None:
    found = blocks(page)
    assert found or page.name != "README.md", "README.md should show runnable examples"
    for n, (lang, code) in enumerate(found):
        if lang == "python":
            cmd = [sys.executable, "-c", code]
        else:
            cmd = ["bash", "-c", shell_script(code)]
        proc = subprocess.run(
            cmd, cwd=tmp_path, env=_env(), capture_output=True, text=True, timeout=600
        )
        assert proc.returncode == 0, (
            f"{page.name} block {n + 1} ({lang}) failed with exit {proc.returncode}:\n{code}\n"
            f"--- stdout ---\n{proc.stdout[-3000:]}\n--- stderr ---\n{proc.stderr[-3000:]}"
        )


def test_shell_script_skips_quick_start_and_prompts() -> None:
    script = shell_script("$ make test\n# comment\n$ rebar verify \\\n  --help\npip install x\n")
    assert script.splitlines()[1:] == ["rebar verify    --help"]
