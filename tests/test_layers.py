"""Imports run one way: cli -> bench -> learned -> baselines -> build -> poses -> env -> datasets -> base.

The test walks every ``import`` statement of the package (module level and inside functions,
since a lazy import is still a dependency) and checks that no subpackage imports one above it.
"""

import ast
from pathlib import Path

import packbench

#: subpackages from top to bottom; a module may import only its own package or lower ones.
#: The base layer (types, config, registry, paths, _io, ...) is every other top-level module.
LAYERS = ["cli", "bench", "learned", "baselines", "build", "poses", "env", "datasets"]
#: top-level modules that sit with the CLI, above everything (they drive the whole library)
TOP = ("cli", "cli_util", "testing")
ROOT = Path(packbench.__file__).parent


def _layer(module: str) -> int:
    parts = module.split(".")
    if len(parts) < 2 or parts[0] != "packbench":
        return len(LAYERS)
    name = parts[1]
    if name in TOP:
        return 0
    return LAYERS.index(name) if name in LAYERS else len(LAYERS)


def _imports(path: Path) -> list[tuple[int, str]]:
    tree = ast.parse(path.read_text(), str(path))
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names if a.name.startswith("packbench")]
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("packbench"):
            out.append((node.lineno, node.module))
    return out


def test_layers__no_subpackage_imports_one_above_it():
    wrong = []
    for path in sorted(ROOT.rglob("*.py")):
        rel = path.relative_to(ROOT.parent).with_suffix("")
        module = ".".join(rel.parts).removesuffix(".__init__")
        if module == "packbench" or module == "packbench._builtins":
            continue  # the registrations name entry points by string; the root re-exports nothing heavy
        own = _layer(module)
        for line, target in _imports(path):
            if _layer(target) < own:
                wrong.append(f"{rel}.py:{line} imports {target}")
    assert wrong == [], "imports that run upward:\n" + "\n".join(wrong)


def test_layers__no_module_import_cycle():
    """Module-level and lazy imports alike; the registry loading its built-in registrations by
    module name is the one deliberate back edge (string entry points), and is not an import."""
    import networkx as nx

    modules = {".".join(p.relative_to(ROOT.parent).with_suffix("").parts).removesuffix(".__init__"): p
               for p in ROOT.rglob("*.py")}
    graph = nx.DiGraph()
    for module, path in modules.items():
        for _, target in _imports(path):
            if target in modules and target != module:
                graph.add_edge(module, target)
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):  # `from packbench.x import module`
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("packbench"):
                for alias in node.names:
                    name = f"{node.module}.{alias.name}"
                    if name in modules and name != module:
                        graph.add_edge(module, name)
    cycles = list(nx.simple_cycles(graph))
    assert cycles == [], f"import cycles: {cycles}"
