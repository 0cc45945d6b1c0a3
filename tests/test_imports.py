"""The package's import structure: data flows one way (scene -> groups -> label maps ->
VASD -> query -> outputs), lower floors never import upper ones, no cycles, and imports
inside functions only for optional dependencies."""

import ast
from pathlib import Path

PKG = Path(__file__).resolve().parents[1] / "gaussdet"
LOWER = ("io", "render", "views", "masks", "grouping", "detect", "vasd", "query")
UPPER = ("gaussdet.pipeline", "gaussdet.sources", "gaussdet.eval", "gaussdet.cli", "gaussdet.store", "gaussdet.config", "gaussdet.demo",
         "gaussdet.viewer", "gaussdet.batch", "gaussdet.distributed")
# Imported inside functions on purpose: optional extras (and viser behind `gaussdet view`).
OPTIONAL = {"transformers", "ultralytics", "segment_anything", "gsplat", "viser", "gaussdet.viewer", "ray"}
# The command layer (the gaussdet.cli package) and the package face import per command /
# on first use (#25: --help must not load torch); every other module keeps its imports at
# the top.
LAZY = {"gaussdet.cli", "gaussdet"}


def _lazy(mod: str) -> bool:
    return mod in LAZY or mod.startswith("gaussdet.cli.")


def _module(p: Path) -> str:
    rel = p.relative_to(PKG.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _imports():
    """module -> (top-level gaussdet imports, function-level imports)."""
    out = {}
    for p in PKG.rglob("*.py"):
        tree = ast.parse(p.read_text())
        top, inner = set(), set()
        for node in tree.body:
            for n in ast.walk(node) if isinstance(node, (ast.If, ast.Try)) else [node]:
                if isinstance(n, ast.ImportFrom) and n.module and n.level == 0:
                    # "from pkg import sub" imports the submodule pkg.sub
                    top.update(f"{n.module}.{a.name}" for a in n.names)
                elif isinstance(n, ast.Import):
                    top.update(a.name for a in n.names)
        for fn in ast.walk(tree):
            if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
                for n in ast.walk(fn):
                    if isinstance(n, ast.ImportFrom) and n.module:
                        inner.add(n.module)
                    elif isinstance(n, ast.Import):
                        inner.update(a.name for a in n.names)
        out[_module(p)] = ({m for m in top if m.startswith("gaussdet")}, inner)
    return out


def test_lower_floors_never_import_upper_ones():
    bad = []
    for mod, (top, inner) in _imports().items():
        floor = mod.split(".")[1] if mod.count(".") else ""
        if floor in LOWER:
            bad += [(mod, m) for m in top | inner if m.startswith(UPPER)]
    assert not bad, bad


def test_no_import_cycles():
    graph = {m: {t for t in top if t != m} for m, (top, _) in _imports().items()}

    def resolve(t):  # "gaussdet.x.y": the module gaussdet.x.y, else gaussdet.x (y a name in it)
        while t and t not in graph:
            t = t.rpartition(".")[0]
        return t

    state, stack = {}, []

    def visit(m):
        state[m] = 1
        stack.append(m)
        for t in graph.get(m, ()):
            t = resolve(t)
            if not t or t == "gaussdet" or t == m or m.startswith(t + "."):  # a package's own init
                continue
            if state.get(t) == 1:
                raise AssertionError("import cycle: " + " -> ".join(stack[stack.index(t):] + [t]))
            if t not in state:
                visit(t)
        stack.pop()
        state[m] = 2

    for m in graph:
        if m not in state:
            visit(m)


def test_function_level_imports_are_optional_dependencies():
    bad = [(mod, m) for mod, (_, inner) in _imports().items() for m in inner
           if m.split(".")[0] not in OPTIONAL and m not in OPTIONAL and not _lazy(mod)]
    assert not bad, bad
