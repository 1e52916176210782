"""The import graph points one way: each package imports only itself and the layers docs/ARCHITECTURE.md allows.

Every import counts, including those inside functions; only a module's ``if __name__ == "__main__":`` block (an
entry point, not a dependency) is skipped.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# folder on disk -> import path (pyproject's package-dir)
FOLDERS = {"opformer_mf": "opformer_mf", "nerf": "opformer_mf.nerf", "templates": "opformer_mf.templates",
           "estimator": "opformer_mf.estimator"}
# package -> the packages it may import (besides itself); listed bottom-up
ALLOWED = {
    "core": set(),
    "bop": {"core"},
    "capture": {"core", "bop"},
    "nerf": {"core"},
    "templates": {"core", "bop", "nerf"},
    "synthetic": {"core", "bop", "templates"},
    "estimator": {"core", "bop", "templates"},
    "training": {"core", "bop", "templates", "synthetic", "estimator"},
    "workflows": {"core", "bop", "capture", "nerf", "templates", "synthetic", "estimator", "training"},
    "cli": {"core", "bop", "capture", "nerf", "templates", "synthetic", "estimator", "training", "workflows"},
}
PREFIXES = [  # longest first
    ("opformer_mf.estimator.training", "training"), ("opformer_mf.estimator", "estimator"),
    ("opformer_mf.templates", "templates"), ("opformer_mf.nerf", "nerf"), ("opformer_mf.synthetic", "synthetic"),
    ("opformer_mf.workflows", "workflows"), ("opformer_mf.capture", "capture"), ("opformer_mf.bop", "bop"),
    ("opformer_mf.cli", "cli"), ("opformer_mf", "core"),
]


def layer_of(module: str) -> str:
    for prefix, layer in PREFIXES:
        if module == prefix or module.startswith(prefix + "."):
            return layer
    raise KeyError(module)


def modules() -> dict[str, Path]:
    out = {}
    for folder, pkg in FOLDERS.items():
        for p in (ROOT / folder).rglob("*.py"):
            parts = [x for x in p.relative_to(ROOT / folder).with_suffix("").parts if x != "__init__"]
            out[".".join([pkg, *parts])] = p
    return out


def _is_main_block(node: ast.AST) -> bool:
    t = getattr(node, "test", None)
    return (isinstance(node, ast.If) and isinstance(t, ast.Compare) and isinstance(t.left, ast.Name)
            and t.left.id == "__name__")


def imported_modules(name: str, path: Path) -> set[str]:
    """Absolute names of the opformer_mf modules ``name`` imports anywhere but in its __main__ block."""
    tree = ast.parse(path.read_text())
    pkg = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
    found: set[str] = set()

    def visit(node: ast.AST) -> None:
        if _is_main_block(node):
            return
        if isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(pkg[: len(pkg) - node.level + 1] + ([node.module] if node.module else []))
            if base.startswith("opformer_mf"):
                found.update(f"{base}.{a.name}" if base in ("opformer_mf",) else base for a in node.names)
        elif isinstance(node, ast.Import):
            found.update(a.name for a in node.names if a.name.startswith("opformer_mf"))
        for child in ast.iter_child_nodes(node):
            visit(child)

    visit(tree)
    return found


def violations(mods: dict[str, Path]) -> list[str]:
    bad = []
    for name, path in sorted(mods.items()):
        src = layer_of(name)
        for dep in sorted(imported_modules(name, path)):
            dst = layer_of(dep)
            if dst != src and dst not in ALLOWED[src]:
                where = path.relative_to(ROOT) if path.is_relative_to(ROOT) else path
                bad.append(f"{where}: {src} imports {dep} ({dst})")
    return bad


def test_imports_point_down_the_layers():
    assert violations(modules()) == []


def test_an_upward_import_is_caught(tmp_path):
    p = tmp_path / "geometry.py"
    p.write_text("def f():\n    from opformer_mf.estimator.pipeline import PoseEstimator\n")
    assert violations({"opformer_mf.geometry": p}) != []
    p.write_text("from . import nocs\nif __name__ == '__main__':\n    from opformer_mf.workflows import demo\n")
    assert violations({"opformer_mf.geometry": p}) == []


@pytest.mark.parametrize("layer", sorted(ALLOWED))
def test_every_layer_has_modules(layer):
    assert any(layer_of(m) == layer for m in modules())
