"""The house rules of the layout, checked on the source: no import cycle, nothing that points up
(each layer imports only its own and lower layers), and modules small or saying why not."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("pipeline", "model")

# Lowest first. A module may import modules of its own layer or a lower one, never a higher one.
LAYERS: list[tuple[str, ...]] = [
    ("pipeline", "pipeline.errors", "pipeline.classes", "pipeline.seeding", "pipeline.numba_kernels"),
    ("pipeline.geometry",),
    ("pipeline.robotcar",),
    ("pipeline.sim", "pipeline.stage_api", "pipeline.stages"),
    ("pipeline.config",),
    ("pipeline.sample_index", "pipeline.shards"),
    ("pipeline.sharing",),
    ("pipeline.engine",),
    ("pipeline.label_eval", "pipeline.sharing_cli"),
    ("model",),
    ("pipeline.__main__",),
]
# The one import allowed to point up: the train and segmenter sections' schemas are
# model.config.TrainConfig and SegmenterConfig (torch-free, importing nothing of the pipeline),
# read by pipeline.config to check stages.yaml's train: and segmenter: sections with the same
# checker as every other section.
UPWARD_ALLOWED = {("pipeline.config", "model.config"), ("pipeline.config.train", "model.config"),
                  ("pipeline.config.segmenter", "model.config")}
MAX_LINES = 400
MAX_FUNCTION_LINES = 80
REASON = re.compile(r"longer than \d+ lines", re.IGNORECASE)   # "Longer than 400 lines because ..."


def modules() -> dict[str, Path]:
    found = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            found[name] = path
    return found


def imports_of(name: str, path: Path, known: dict[str, Path]) -> set[str]:
    """Every project module ``name`` imports, at module level or inside functions, including
    ``importlib.import_module("literal")``."""
    tree = ast.parse(path.read_text(), str(path))
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    targets: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            targets.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            targets.add(mod)
            targets.update(f"{mod}.{a.name}" for a in node.names)
        elif (isinstance(node, ast.Call) and getattr(node.func, "attr", None) == "import_module"
              and node.args and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str)):
            targets.add(node.args[0].value)
    return {t for t in targets if t in known and t != name}


def layer_of(name: str) -> int:
    if name == "pipeline":                    # the package's __init__: a docstring and __version__
        return 0
    best, rank = -1, None
    for i, prefixes in enumerate(LAYERS):
        for prefix in prefixes:
            if (name == prefix or name.startswith(prefix + ".")) and len(prefix) > best:
                best, rank = len(prefix), i
    assert rank is not None, f"{name}: in no layer of tests/test_layout.py: add it where it belongs"
    return rank


@pytest.fixture(scope="module")
def graph() -> dict[str, set[str]]:
    known = modules()
    return {name: imports_of(name, path, known) for name, path in known.items()}


def test_nothing_points_up(graph):
    up = [f"{a} (layer {layer_of(a)}) imports {b} (layer {layer_of(b)})"
          for a, targets in graph.items() for b in sorted(targets)
          if layer_of(b) > layer_of(a) and (a, b) not in UPWARD_ALLOWED]
    assert not up, "imports that point up:\n" + "\n".join(up)


def test_no_import_cycle(graph):
    colour: dict[str, int] = {}
    cycles: list[list[str]] = []

    def visit(node: str, stack: list[str]) -> None:
        colour[node] = 1
        stack.append(node)
        for nxt in sorted(graph[node]):
            if colour.get(nxt) == 1:
                cycles.append(stack[stack.index(nxt):] + [nxt])
            elif nxt not in colour:
                visit(nxt, stack)
        stack.pop()
        colour[node] = 2

    for node in sorted(graph):
        if node not in colour:
            visit(node, [])
    assert not cycles, "import cycles:\n" + "\n".join(" -> ".join(c) for c in cycles)


def test_modules_and_functions_are_small_or_say_why():
    """Over MAX_LINES lines, a module says why in its docstring; over MAX_FUNCTION_LINES, a
    function says why in its docstring or in a comment on its first lines."""
    long = []
    for name, path in modules().items():
        text = path.read_text()
        tree = ast.parse(text)
        lines = text.splitlines()
        if len(lines) > MAX_LINES and not REASON.search(ast.get_docstring(tree) or ""):
            long.append(f"{path.relative_to(ROOT)}: {len(lines)} lines")
        for node in ast.walk(tree):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                head = (ast.get_docstring(node) or "") + "\n".join(lines[node.lineno - 1: node.lineno + 3])
                if n > MAX_FUNCTION_LINES and not REASON.search(head):
                    long.append(f"{path.relative_to(ROOT)}:{node.lineno} {node.name}: {n} lines")
    assert not long, "too long, and no reason given:\n" + "\n".join(long)
