"""ARCHITECTURE.md's import table, enforced: every `import emass.X` (module level or inside a function) of
the product's Python files stays within what the table lets the file's part import. Parts reached through
registries by name (URL schemes, subcommands) are not imports and are not counted."""

from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# part (package prefix) -> the parts of emass it may import, read from the table's "may import" column
# by the names it uses (protocol, physics, sim_backend, bench, analysis); the table is parsed below so that
# an edit of the table changes the test
PART_OF_ROW = {
    "protocol/": "emass.protocol",
    "sim_backend/physics/": "emass.sim_backend.physics",
    "sim_backend/": "emass.sim_backend",
    "bench/": "emass.bench",
    "analysis/": "emass.analysis",
    "sweep/": "emass.sweep",
    "flight/": "emass.flight",
}
WORDS = {
    "protocol": ("emass.protocol",),
    "physics": ("emass.sim_backend.physics",),
    "sim_backend": ("emass.sim_backend",),
    "bench": ("emass.bench",),
    "analysis": ("emass.analysis",),
    "sweep": ("emass.sweep",),
    "flight": ("emass.flight",),
}


def table() -> dict[str, tuple[str, ...]]:
    """package -> allowed emass prefixes (its own included)."""
    out: dict[str, tuple[str, ...]] = {}
    for line in (ROOT / "ARCHITECTURE.md").read_text().splitlines():
        m = re.match(r"\| `([a-z_/]+)`[^|]*\|[^|]*\| (.*) \|\s*$", line)
        if not m or m.group(1) not in PART_OF_ROW:
            continue
        pkg = PART_OF_ROW[m.group(1)]
        allowed = [pkg]
        for word, prefixes in WORDS.items():
            if re.search(rf"\b{word}\b", m.group(2)):
                allowed += prefixes
        out.setdefault(pkg, tuple(allowed))
    return out


def package_of(path: Path) -> str | None:
    rel = path.relative_to(ROOT).as_posix()
    best = None
    for prefix, pkg in PART_OF_ROW.items():
        if rel.startswith(prefix) and (best is None or len(prefix) > len(best[0])):
            best = (prefix, pkg)
    return best[1] if best else None


def imports(path: Path) -> list[tuple[int, str]]:
    tree = ast.parse(path.read_text(), str(path))
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.append((node.lineno, node.module))
    # `from emass import __version__`: the root package belongs to every part
    return [(n, m) for n, m in out if m.startswith("emass.")]


def violations() -> list[str]:
    rules = table()
    bad = []
    for path in sorted(ROOT.glob("*/**/*.py")):
        rel = path.relative_to(ROOT).as_posix()
        if rel.startswith(("tests/", ".venv/", "build/")) or "/build/" in rel:
            continue
        pkg = package_of(path)
        if pkg is None or pkg not in rules:
            continue
        allowed = rules[pkg]
        for line, mod in imports(path):
            if not any(mod == a or mod.startswith(a + ".") for a in allowed):
                bad.append(f"{rel}:{line} imports {mod} ({pkg} may import {', '.join(allowed)})")
    return bad


def test_the_table_covers_the_parts() -> None:
    rules = table()
    assert {"emass.protocol", "emass.sim_backend.physics", "emass.sim_backend", "emass.bench",
            "emass.analysis"} <= set(rules)
    assert rules["emass.protocol"] == ("emass.protocol",)


def test_no_part_imports_from_its_right() -> None:
    assert violations() == []
