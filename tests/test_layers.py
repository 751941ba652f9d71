"""The package's layering, checked from its imports (lazy ones inside functions included): every module imports
only from its own layer or the layers below it, and no two modules import each other, however indirectly.
README.md, "Layout of the code", states the same order."""
from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# lowest first; a module belongs to the entry with its longest prefix
LAYERS = [
    ("foundation", ["onlinepg_ti", "onlinepg_ti.errors", "onlinepg_ti.labels", "onlinepg_ti.memory",
                    "onlinepg_ti.backend", "onlinepg_ti.deps", "onlinepg_ti.kernels.constants"]),
    ("kernels", ["onlinepg_ti.kernels"]),
    ("raster", ["onlinepg_ti.raster"]),
    ("io", ["onlinepg_ti.io"]),
    ("config", ["onlinepg_ti.config"]),
    ("synth", ["onlinepg_ti.synth"]),
    ("mapping", ["onlinepg_ti.mapping"]),
    ("panoptic", ["onlinepg_ti.panoptic"]),
    ("render", ["onlinepg_ti.render"]),
    ("query", ["onlinepg_ti.query"]),
    ("eval", ["onlinepg_ti.eval"]),
    ("outputs", ["onlinepg_ti.export", "onlinepg_ti.viewer"]),
    ("pipeline", ["onlinepg_ti.pipeline"]),
    # numpy oracles: for the tests and the benchmarks only, so nothing of the library may import them
    ("reference", ["onlinepg_ti.reference"]),
    ("app", ["onlinepg_ti.cli", "onlinepg_ti.__main__", "onlinepg_ti.batch", "onlinepg_ti.bench"]),
]


def module_files() -> dict:
    out = {}
    for f in list((ROOT / "src" / "onlinepg_ti").rglob("*.py")) + list((ROOT / "kernels").rglob("*.py")):
        if (ROOT / "kernels") in f.parents:
            parts = ["onlinepg_ti", "kernels"] + list(f.relative_to(ROOT / "kernels").with_suffix("").parts)
        else:
            parts = list(f.relative_to(ROOT / "src").with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = f
    return out


def imports(modules: dict) -> dict:
    """module -> the project modules it imports (``from a.b import c`` counts a.b, and a.b.c where that is one)."""
    graph = {}
    for m, f in modules.items():
        pkg = m if f.name == "__init__.py" else m.rsplit(".", 1)[0]
        got = set()
        for node in ast.walk(ast.parse(f.read_text(), str(f))):
            if isinstance(node, ast.ImportFrom):
                if node.level:
                    base = pkg.split(".")[:len(pkg.split(".")) - node.level + 1]
                    mod = ".".join(base + ([node.module] if node.module else []))
                else:
                    mod = node.module or ""
                cands = [mod] + [f"{mod}.{a.name}" for a in node.names]
            elif isinstance(node, ast.Import):
                cands = [a.name for a in node.names]
            else:
                continue
            got |= {c for c in cands if c in modules and c != m}
        graph[m] = got
    return graph


def layer_of(module: str) -> int:
    best, level = -1, None
    for i, (_, prefixes) in enumerate(LAYERS):
        for p in prefixes:
            if (module == p or module.startswith(p + ".")) and len(p) > best:
                best, level = len(p), i
    return level


def test_every_module_has_a_layer():
    missing = [m for m in module_files() if layer_of(m) is None]
    assert not missing, f"place these in LAYERS (tests/test_layers.py) and README's layout: {missing}"


def test_no_import_runs_up_a_layer():
    graph = imports(module_files())
    up = [f"{m} ({LAYERS[layer_of(m)][0]}) imports {t} ({LAYERS[layer_of(t)][0]})"
          for m, ts in sorted(graph.items()) for t in sorted(ts) if layer_of(t) > layer_of(m)]
    assert not up, "\n".join(up)


def test_no_import_cycle():
    graph = imports(module_files())
    index, low, stack, on, cycles = {}, {}, [], set(), []

    def visit(v):  # Tarjan's strongly connected components
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                cycles.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    assert not cycles, cycles


def test_the_checks_see_an_upward_import(tmp_path, monkeypatch):
    """The checks can fail: a kernel module that imports the pipeline is caught, and so is a cycle."""
    mods = {"onlinepg_ti.kernels.fake": tmp_path / "fake.py", "onlinepg_ti.pipeline": tmp_path / "pipeline.py"}
    mods["onlinepg_ti.kernels.fake"].write_text("def f():\n    from onlinepg_ti import pipeline\n")
    mods["onlinepg_ti.pipeline"].write_text("from onlinepg_ti.kernels import fake\n")
    graph = imports(mods)
    assert graph == {"onlinepg_ti.kernels.fake": {"onlinepg_ti.pipeline"},
                     "onlinepg_ti.pipeline": {"onlinepg_ti.kernels.fake"}}
    assert layer_of("onlinepg_ti.pipeline") > layer_of("onlinepg_ti.kernels.fake")


def test_every_package_is_installed():
    """pyproject.toml lists the packages a non-editable install (CI's, a user's) ships: every folder of the
    source with an ``__init__.py`` must be one of them."""
    import tomllib

    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = {".".join(f.parent.relative_to(ROOT / "src").parts) for f in (ROOT / "src").rglob("__init__.py")}
    assert found <= listed, sorted(found - listed)
