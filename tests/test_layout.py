"""The house rules, read from the code's own import statements (those inside functions too).

Imports flow one way: ``rebar_env`` <- ``shield`` <- ``training``; inside ``shield``, the offline
verifier (``shield.verify``) and the runtime shield (``shield.runtime``) never import each other:
they meet only in the certificate (``shield.certificate``).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _imports(path: Path) -> set[str]:
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            found.add(node.module)
    return found


def _files(folder: str) -> list[Path]:
    return sorted((ROOT / folder).rglob("*.py"))


@pytest.mark.parametrize(
    "folder, forbidden",
    [
        ("rebar_env", ("shield", "training")),
        ("shield", ("training",)),
        ("shield/verify", ("shield.runtime",)),
        ("shield/runtime", ("shield.verify",)),
        ("shield/certificate", ("shield.verify", "shield.runtime")),
    ],
)
def test_imports_flow_one_way(folder, forbidden):
    bad = {
        f"{p.relative_to(ROOT)} imports {m}"
        for p in _files(folder)
        for m in _imports(p)
        if any(m == f or m.startswith(f + ".") for f in forbidden)
    }
    assert not bad, sorted(bad)


def test_no_import_circles_between_modules():
    """No module of the three packages imports (transitively) a module that imports it back,
    counting every import statement, those inside functions too (a lazy import that closes a
    circle is still a circle of the house)."""
    modules = {}
    for pkg in ("rebar_env", "shield", "training"):
        for p in _files(pkg):
            parts = p.relative_to(ROOT).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            modules[name] = _imports(p)
    graph = {m: {d for d in deps if d in modules and d != m} for m, deps in modules.items()}
    # a package's __init__ re-exporting its own modules is not a circle of the house
    for m in graph:
        graph[m] = {d for d in graph[m] if not m.startswith(d + ".")}
    state: dict[str, int] = {}

    def visit(m: str, path: list[str]) -> None:
        state[m] = 1
        for d in graph[m]:
            if state.get(d) == 1:
                raise AssertionError(" -> ".join(path[path.index(d):] + [m, d]) if d in path
                                     else f"{m} -> {d}")  # fmt: skip
            if d not in state:
                visit(d, path + [m])
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m, [])
