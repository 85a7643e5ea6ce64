"""The package's imports run one way: from the command line down to the base, never up.

Every import counts, the ones inside functions and under ``TYPE_CHECKING`` too, so a cycle cannot
hide behind a local import. A new module must be given its layer here.
"""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parent.parent / "uwbposed"

# From the bottom up. A module belongs to the layer with the longest prefix that names it or a
# package above it; the package itself (its __init__, the version) is named exactly and is no
# prefix, so a module nobody placed has no layer. A module may import its own layer and the
# layers below.
PACKAGE_ITSELF = "uwbposed"
LAYERS: list[tuple[str, tuple[str, ...]]] = [
    ("base", (PACKAGE_ITSELF, "uwbposed.types", "uwbposed.clock", "uwbposed.ticker", "uwbposed.backoff",
              "uwbposed.logs", "uwbposed.plugins", "uwbposed.exits", "uwbposed.signals", "uwbposed.outputs")),
    ("core", ("uwbposed.config", "uwbposed.uwblog", "uwbposed.frames", "uwbposed.features", "uwbposed.stance",
              "uwbposed.model", "uwbposed.posture", "uwbposed.zenoh_session", "uwbposed.bus", "uwbposed.sources",
              "uwbposed.robots", "uwbposed.onnxgraph", "uwbposed.override")),
    ("service", ("uwbposed.pipeline", "uwbposed.replay", "uwbposed.service")),
    ("components", ("uwbposed.components",)),
    ("commands", ("uwbposed.commands", "uwbposed.training", "uwbposed.devtools", "uwbposed.testkit")),
    ("cli", ("uwbposed.cli", "uwbposed.__main__")),
]


def module_name(path: Path, package: Path = PACKAGE) -> str:
    parts = list(path.relative_to(package.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def layer_of(module: str) -> int:
    best, best_len = -1, -1
    for i, (_, prefixes) in enumerate(LAYERS):
        for p in prefixes:
            if (module == p or (p != PACKAGE_ITSELF and module.startswith(p + "."))) and len(p) > best_len:
                best, best_len = i, len(p)
    return best


def imports_of(path: Path, root: Path = PACKAGE) -> set[str]:
    """The uwbposed modules this file imports, anywhere in it."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    name = module_name(path, root)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                mod = ".".join([*base, node.module] if node.module else base)
            else:
                mod = node.module or ""
            found.add(mod)
            # `from uwbposed.x import y` may name the module uwbposed.x.y
            found.update(f"{mod}.{a.name}" for a in node.names)
    modules = {module_name(p, root) for p in root.rglob("*.py")}
    return {m for m in found if m in modules}


def graph(root: Path = PACKAGE) -> dict[str, set[str]]:
    return {module_name(p, root): imports_of(p, root) for p in sorted(root.rglob("*.py"))}


def unplaced(root: Path = PACKAGE) -> list[str]:
    return sorted(m for m in graph(root) if layer_of(m) < 0)


def test_every_module_has_a_layer() -> None:
    missing = unplaced()
    assert not missing, f"give these modules a layer in tests/test_layers.py: {missing}"


def test_a_module_of_no_layer_is_found(tmp_path: Path) -> None:
    """A copy of the package's layout with one module more, placed nowhere: the check names it,
    and only it (a top-level module, and one in a placed package's sibling)."""
    pkg = tmp_path / "uwbposed"
    for rel in ("__init__.py", "types.py", "robots/__init__.py", "robots/base.py", "service.py"):
        (pkg / rel).parent.mkdir(parents=True, exist_ok=True)
        (pkg / rel).write_text("", encoding="utf-8")
    assert unplaced(pkg) == []
    (pkg / "newthing.py").write_text("from uwbposed import types\n", encoding="utf-8")
    (pkg / "extras").mkdir()
    (pkg / "extras" / "__init__.py").write_text("", encoding="utf-8")
    assert unplaced(pkg) == ["uwbposed.extras", "uwbposed.newthing"]


def test_no_import_runs_upward() -> None:
    upward = []
    for mod, deps in graph().items():
        for dep in deps:
            if dep == "uwbposed":
                continue  # the package's __init__ (its version) is below everything
            if layer_of(dep) > layer_of(mod):
                upward.append(f"{mod} ({LAYERS[layer_of(mod)][0]}) imports {dep} ({LAYERS[layer_of(dep)][0]})")
    assert not upward, "imports that run up a layer:\n" + "\n".join(sorted(upward))


def test_no_cycles() -> None:
    # a module importing its own package (its __init__) is not a cycle of modules
    g = {m: {d for d in deps if d not in (m, "uwbposed") and not m.startswith(d + ".")}
         for m, deps in graph().items()}
    state: dict[str, int] = {}
    cycles: list[list[str]] = []

    def visit(node: str, stack: list[str]) -> None:
        state[node] = 1
        stack.append(node)
        for dep in sorted(g.get(node, ())):
            if state.get(dep) == 1:
                cycles.append([*stack[stack.index(dep):], dep])
            elif dep not in state:
                visit(dep, stack)
        stack.pop()
        state[node] = 2

    for m in sorted(g):
        if m not in state:
            visit(m, [])
    assert not cycles, "import cycles:\n" + "\n".join(" -> ".join(c) for c in cycles)
