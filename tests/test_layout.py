"""The package's shape (issue 13): no import circle between difflight's modules (imports
inside functions count too), no module over 450 lines, no private names in experiments/."""

import ast
import pathlib

ROOT = pathlib.Path(__file__).resolve().parent.parent
PKG = ROOT / "difflight"


def _imports(path: pathlib.Path, modules: set[str]) -> set[str]:
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        names = []
        if isinstance(node, ast.ImportFrom):
            if node.level == 1:
                names = [node.module.split(".")[0]] if node.module else [a.name for a in
                                                                          node.names]
            elif node.module and node.module.startswith("difflight."):
                names = [node.module.split(".")[1]]
            elif node.module == "difflight":
                names = [a.name for a in node.names]
        elif isinstance(node, ast.Import):
            names = [a.name.split(".")[1] for a in node.names
                     if a.name.startswith("difflight.")]
        out.update(n for n in names if n in modules and n != path.stem)
    return out


def test_no_import_circle():
    modules = {p.stem for p in PKG.glob("*.py")}
    graph = {p.stem: _imports(p, modules) for p in PKG.glob("*.py")}
    state: dict[str, int] = {}  # 1 on the current path, 2 done

    def visit(m, path):
        state[m] = 1
        for n in sorted(graph[m]):
            assert state.get(n) != 1, "import circle: " + " -> ".join(path + [m, n])
            if n not in state:
                visit(n, path + [m])
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m, [])


def test_no_module_over_450_lines():
    sizes = {p.name: len(p.read_text().splitlines()) for p in PKG.glob("*.py")}
    assert max(sizes.values()) <= 450, {k: v for k, v in sizes.items() if v > 450}


def test_experiments_use_only_the_public_api():
    bad = []
    for p in sorted((ROOT / "experiments").glob("*.py")):
        for node in ast.walk(ast.parse(p.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module and (
                    node.module.startswith("difflight._")
                    or (node.module == "difflight"
                        and any(a.name.startswith("_") for a in node.names))):
                bad.append(f"{p.name}:{node.lineno}")
            if isinstance(node, ast.Import) and any(a.name.startswith("difflight._")
                                                    for a in node.names):
                bad.append(f"{p.name}:{node.lineno}")
            if (isinstance(node, ast.Attribute) and node.attr == "insert"
                    and isinstance(node.value, ast.Attribute) and node.value.attr == "path"):
                bad.append(f"{p.name}:{node.lineno} (sys.path edit)")
    assert not bad, bad
