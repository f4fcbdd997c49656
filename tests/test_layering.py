"""Data flows env -> buffer -> models -> planners -> certify -> train -> harness (STYLE §2).

A module may import only from layers to its left (or its own layer); this test parses every
module's imports with ``ast`` and fails on any arrow that points back.
"""
import ast
import pathlib

import torchrl_salved

LAYERS = ["validation", "envs", "data", "models", "planners", "certify", "train", "harness"]
ROOT = pathlib.Path(torchrl_salved.__file__).parent


def _layer(module: str) -> str | None:
    parts = module.split(".")
    if parts[0] != "torchrl_salved" or len(parts) < 2:
        return None
    return parts[1]


def _imports(path: pathlib.Path):
    tree = ast.parse(path.read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            yield from (alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            yield node.module


def test_every_import_points_left():
    bad = []
    for path in ROOT.rglob("*.py"):
        rel = path.relative_to(ROOT)
        own = rel.parts[0].removesuffix(".py")
        if own == "__init__" or own == "__main__":
            continue  # the package root re-exports everything
        assert own in LAYERS, f"{rel} is in no layer; add it to LAYERS in this test"
        for module in _imports(path):
            target = _layer(module)
            if target is not None and LAYERS.index(target) > LAYERS.index(own):
                bad.append(f"{rel} imports {module}")
    assert not bad, "imports pointing back: " + "; ".join(bad)
