"""Data flows env -> buffer -> models -> planners -> config -> run folders -> build -> certify
-> train -> harness (STYLE §2).

A module may import only from layers to its left (or its own layer); this test parses every
module's imports with ``ast`` and fails on any arrow that points back. Inside a layer the imports
form no circle either (a lazy import inside a function counts: it hides a circle, it does not
remove it). ``cli_args`` (the dataclass-to-command-line parser) imports nothing of the package.
Runs are built from a config in ``build`` only: ``certify`` and ``train`` construct no model, env
or planner themselves.
"""

import ast
import pathlib

import torchrl_salved

LAYERS = [
    "validation",
    "seeds",
    "cli_args",
    "envs",
    "data",
    "models",
    "planners",
    "config",
    "run_dir",
    "build",
    "certify",
    "train",
    "harness",
]
BUILT = {
    "PointBotEnv",
    "ProbabilisticEnsemble",
    "EnsembleModelEnv",
    "LyapunovValue",
    "EnsembleValue",
    "SafeSet",
    "SafeCEMPlanner",
    "CEMPlanner",
    "WitnessPolicy",
}
"""Constructed from a config by ``torchrl_salved.build`` only (above it)."""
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


def _module_graph() -> dict[str, set[str]]:
    """``module -> modules of the package it imports`` (``envs.task``, ...; a package is its ``__init__``),
    every import counted, at the top of the file or inside a function."""
    names = {}
    for path in ROOT.rglob("*.py"):
        parts = path.relative_to(ROOT).with_suffix("").parts
        names[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    graph = {}
    for name, path in names.items():
        out = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                out.update(_short(alias.name) for alias in node.names)
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                for alias in node.names:  # ``from pkg import module``: the module; ``import name``: the package
                    sub = _short(f"{node.module}.{alias.name}")
                    out.add(sub if sub in names else _short(node.module))
        graph[name] = {m for m in out if m in names} - {name}
    return graph


def _short(module: str) -> str:
    """``torchrl_salved.envs.task`` -> ``envs.task``; another package's module keeps its name."""
    first, _, rest = module.partition(".")
    return rest if first == "torchrl_salved" else module


def _circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index, low, stack, found = {}, {}, [], []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            part = stack[stack.index(v) :]
            del stack[stack.index(v) :]
            if len(part) > 1:
                found.append(sorted(part))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_no_import_circle_inside_a_package():
    circles = _circles(_module_graph())
    assert not circles, "import circles (move the shared part into a module both import): " + "; ".join(
        " <-> ".join(c) for c in circles
    )


def test_the_circle_check_finds_a_circle():
    assert _circles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _circles({"a": {"b"}, "b": set()}) == []


def test_certify_and_train_build_runs_through_build():
    bad = []
    for layer in ("certify", "train"):
        for path in (ROOT / layer).rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text())):
                if isinstance(node, ast.Call):
                    name = getattr(node.func, "id", getattr(node.func, "attr", None))
                    if name in BUILT or name == "from_config":
                        bad.append(f"{path.relative_to(ROOT)}:{node.lineno} calls {name}")
    assert not bad, "construct these with torchrl_salved.build: " + "; ".join(bad)


def test_cli_args_imports_nothing_of_the_package():
    assert not [m for m in _imports(ROOT / "cli_args.py") if m.startswith("torchrl_salved")]
