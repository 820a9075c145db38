"""Every code block in README.md and docs/*.md runs as written, so the documentation cannot rot.

Blocks run in order, one temporary folder per page (a later block may use what an earlier one
wrote). ``python`` blocks run as scripts; ``bash``/``console``/``sh`` blocks run line by line in
bash (``$ `` prompts and comments are stripped). Two kinds of line are documented but not run,
because this very test suite is what they run: ``make demo`` / ``make test`` (the quick start,
which ``.ci/run`` itself executes) and ``pip install`` lines (the package is installed already).
Blocks fenced as ``text`` are output, not code. A ``python`` block whose first line is
``# requires: mod1, mod2`` (an optional library, e.g. ``ray.rllib``) runs only where those
modules import; elsewhere it is skipped, and said so.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import warnings
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
FENCE = re.compile(r"^```([\w-]*)[^\n]*\n(.*?)^```", re.S | re.M)
SHELL = {"bash", "sh", "console", "shell"}
REQUIRES = re.compile(r"\A# requires: *([\w., ]+)\n")
MISSING = 77  # the exit code of a block whose required modules do not import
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


def python_script(code: str) -> str:
    """A ``python`` block as run: a ``# requires:`` first line becomes an import check that
    exits with :data:`MISSING` when one of the modules does not import."""
    found = REQUIRES.match(code)
    if not found:
        return code
    modules = [m.strip() for m in found.group(1).split(",") if m.strip()]
    check = (
        "import importlib, sys\n"
        f"for _m in {modules!r}:\n"
        "    try:\n"
        "        importlib.import_module(_m)\n"
        "    except ImportError:\n"
        f"        sys.exit({MISSING})\n"
    )
    return check + code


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
    skipped = []
    for n, (lang, code) in enumerate(found):
        if lang == "python":
            cmd = [sys.executable, "-c", python_script(code)]
        else:
            cmd = ["bash", "-c", shell_script(code)]
        proc = subprocess.run(
            cmd, cwd=tmp_path, env=_env(), capture_output=True, text=True, timeout=600
        )
        if lang == "python" and REQUIRES.match(code) and proc.returncode == MISSING:
            skipped.append(f"block {n + 1} ({REQUIRES.match(code).group(1).strip()})")
            continue
        assert proc.returncode == 0, (
            f"{page.name} block {n + 1} ({lang}) failed with exit {proc.returncode}:\n{code}\n"
            f"--- stdout ---\n{proc.stdout[-3000:]}\n--- stderr ---\n{proc.stderr[-3000:]}"
        )


    if skipped:
        warnings.warn(f"{page.name}: not installed, not run: {', '.join(skipped)}", stacklevel=1)


def test_a_block_for_a_library_not_installed_exits_missing(tmp_path: Path) -> None:
    code = "# requires: json, no_such_module_here\nraise SystemExit(3)\n"
    proc = subprocess.run([sys.executable, "-c", python_script(code)], cwd=tmp_path)
    assert proc.returncode == MISSING
    present = subprocess.run(
        [sys.executable, "-c", python_script("# requires: json\nraise SystemExit(3)\n")]
    )
    assert present.returncode == 3  # runs where the modules import
    assert python_script("print(1)\n") == "print(1)\n"


def test_shell_script_skips_quick_start_and_prompts() -> None:
    script = shell_script("$ make test\n# comment\n$ rebar verify \\\n  --help\npip install x\n")
    assert script.splitlines()[1:] == ["rebar verify    --help"]
