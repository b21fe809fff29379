"""The package's folders are its layers: a module imports only from the layers below
its own (or from its own folder), and no imports run in a circle."""
import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1] / "torchdoa"
# Lowest first; folders of one rank do not import each other.
RANKS = {"functional": 0, "models": 0, "selectors": 1, "weightings": 1, "io": 2, "core": 3,
         "simulation": 3, "tuning": 4, "experiments": 5, "apps": 6}


def layered_modules():
    """``{module name: path}`` of every module inside a layer folder (the top-level
    files are the public API and the one-release re-exports of old paths)."""
    out = {}
    for path in ROOT.rglob("*.py"):
        rel = path.relative_to(ROOT)
        if len(rel.parts) < 2:
            continue
        name = ".".join(("torchdoa",) + rel.with_suffix("").parts)
        out[name.removesuffix(".__init__")] = path
    return out


def imports_of(name: str, path: Path, known: set) -> set:
    """The torchdoa modules ``name`` imports, anywhere in its body (lazy imports too)."""
    is_pkg = path.name == "__init__.py"
    package = name if is_pkg else name.rsplit(".", 1)[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            targets = [mod] + [f"{mod}.{a.name}" for a in node.names]
        else:
            continue
        for t in targets:
            if t.startswith("torchdoa"):
                # the longest known module the name starts with
                while t and t not in known:
                    t = t.rsplit(".", 1)[0] if "." in t else ""
                if t and t != name:
                    found.add(t)
    return found


def layer(name: str) -> str:
    return name.split(".")[1]


def test_imports_go_down_the_layers():
    mods = layered_modules()
    assert {layer(m) for m in mods} == set(RANKS)
    known = set(mods) | {"torchdoa"}
    wrong = []
    for name, path in mods.items():
        for target in imports_of(name, path, known):
            if target == "torchdoa" or target not in mods:
                wrong.append(f"{name} imports {target}, a path outside the layers")
                continue
            a, b = layer(name), layer(target)
            if a != b and RANKS[b] >= RANKS[a]:
                wrong.append(f"{name} ({a}) imports {target} ({b})")
    assert not wrong, "\n".join(wrong)


def test_no_import_cycles():
    mods = layered_modules()
    known = set(mods)
    graph = {n: imports_of(n, p, known) for n, p in mods.items()}
    # A package's __init__ importing its own modules is how a registry is filled.
    for n in graph:
        graph[n] = {t for t in graph[n] if not (t.startswith(n + ".") and n in known)}
    state, stack, cycles = {}, [], []

    def visit(n):
        state[n] = 1
        stack.append(n)
        for t in sorted(graph.get(n, ())):
            if state.get(t) == 1:
                cycles.append(stack[stack.index(t):] + [t])
            elif t not in state:
                visit(t)
        stack.pop()
        state[n] = 2

    for n in sorted(graph):
        if n not in state:
            visit(n)
    assert not cycles, "\n".join(" -> ".join(c) for c in cycles)


def test_the_walk_sees_an_upward_import(tmp_path):
    """The check itself: a functional module importing the pipeline is caught."""
    bad = tmp_path / "torchdoa" / "functional" / "bad.py"
    bad.parent.mkdir(parents=True)
    bad.write_text("from ..core.pipeline import Pipeline\n")
    found = imports_of("torchdoa.functional.bad", bad, {"torchdoa.core.pipeline"})
    assert found == {"torchdoa.core.pipeline"}
    assert RANKS[layer("torchdoa.core.pipeline")] > RANKS["functional"]
