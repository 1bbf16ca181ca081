"""The package's import graph (every import, those inside functions too) runs one way:
no cycle, the scan's geometry (raster) and the controller's design (design) below
tracking, scanning, tuning and the Gymnasium environment, and no module takes another's
private (underscore) names."""

import ast
from pathlib import Path

import afmsim

ROOT = Path(afmsim.__file__).parent


def _modules() -> dict[str, Path]:
    out = {}
    for p in sorted(ROOT.rglob("*.py")):
        parts = ("afmsim",) + p.relative_to(ROOT).with_suffix("").parts
        out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = p
    return out


def _graph() -> tuple[dict[str, set[str]], list[str]]:
    """Each module's afmsim imports, and the private names taken from another module."""
    mods = _modules()
    deps: dict[str, set[str]] = {m: set() for m in mods}
    private = []
    for m, p in mods.items():
        aliases = {}
        tree = ast.parse(p.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                for a in node.names:
                    if a.name in mods:
                        deps[m].add(a.name)
                        aliases[a.asname or a.name] = a.name
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module in mods:
                for a in node.names:
                    sub = f"{node.module}.{a.name}"
                    if sub in mods:  # a module (afmsim._native among them), not a name
                        deps[m].add(sub)
                        aliases[a.asname or a.name] = sub
                    else:
                        deps[m].add(node.module)
                        if a.name.startswith("_"):
                            private.append(f"{m}: from {node.module} import {a.name}")
        for node in ast.walk(tree):
            if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name)
                    and node.value.id in aliases and node.attr.startswith("_")
                    and not node.attr.startswith("__")):
                private.append(f"{m}: {node.value.id}.{node.attr}")
        deps[m].discard(m)
    return deps, private


def _above(deps: dict[str, set[str]], m: str) -> set[str]:
    """Every module m imports, directly or through others (the package's __init__,
    which re-exports, left out)."""
    seen, todo = set(), [m]
    while todo:
        for d in deps[todo.pop()] - seen - {"afmsim"}:
            seen.add(d)
            todo.append(d)
    return seen


def test_no_cycle():
    deps, _ = _graph()
    for m in deps:
        assert m not in _above(deps, m), f"{m} imports itself through others"


def test_geometry_and_design_lie_below_their_users():
    deps, _ = _graph()
    users = {"afmsim.scan", "afmsim.experiments", "afmsim.env", "afmsim.tune",
             "afmsim.reproduce", "afmsim.cli"}
    for low in ("afmsim.raster", "afmsim.design"):
        up = {d for d in _above(deps, low) if d in users or d.startswith("afmsim.cli")}
        assert not up, f"{low} imports {sorted(up)}"
    assert "afmsim.raster" in deps["afmsim.design"]  # the scan loop's identification engages
    for user in ("afmsim.scan", "afmsim.env", "afmsim.tune"):
        assert {"afmsim.raster", "afmsim.design"} <= deps[user]


def test_no_module_takes_another_modules_private_names():
    _, private = _graph()
    assert private == []
