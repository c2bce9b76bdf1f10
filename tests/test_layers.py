"""The package's layers (``/work/shared/DESIGN.md``, "Layers"): a module imports only from its
own layer or the layers below it, and no two modules import each other, directly or round
a circle.

Decisions (see docs/architecture.md):

* every import counts, the lazy ones inside functions included: a lazy import is a
  dependency at run time all the same (the three circles issue 21 found all closed through
  one), and the layers say where a concept lives, not when it is loaded;
* a module may import from its own layer (``effects`` defines its parameters with
  ``params``; ``logio`` reads commands with ``sim.commands``); the cycle check keeps those
  imports one way;
* ``interrupt`` (signal handling) and ``processes`` (the worker pool) belong to the ground
  floor with ``errors``, ``outputs`` and ``jsonio``;
* the package itself (``s2r_sysid/__init__.py``) registers the Gymnasium environment
  through ``sim.registration``, which imports nothing of the package; ``import s2r_sysid``
  (for ``__version__``) is allowed everywhere, as every submodule's import runs it anyway;
  ``__main__`` is the CLI's.
"""

from __future__ import annotations

import ast
import functools
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "s2r_sysid"

#: Top to bottom, as in DESIGN.md (``loop`` does not exist yet).
LAYERS: tuple[tuple[str, ...], ...] = (
    ("cli", "__main__"),
    ("loop", "study"),
    ("randomize", "render"),
    ("deploy",),
    ("diagnose",),
    ("identify", "rig"),
    ("control", "protocol"),
    ("sim", "logio"),
    ("effects", "params"),
    ("errors", "outputs", "jsonio", "interrupt", "processes", "progress"),
)
#: What ``import s2r_sysid`` alone loads.
PACKAGE_IMPORTS = ("s2r_sysid.sim", "s2r_sysid.sim.registration")


def _modules() -> dict[str, Path]:
    out = {}
    for path in PACKAGE.rglob("*.py"):
        parts = list(path.relative_to(ROOT).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


MODULES = _modules()


def layer(module: str) -> int:
    """0 for the ground floor, counting up; ``s2r_sysid`` itself is -1."""
    if module == "s2r_sysid":
        return -1
    top = module.split(".")[1]
    for i, names in enumerate(LAYERS):
        if top in names:
            return len(LAYERS) - 1 - i
    raise AssertionError(f"s2r_sysid.{top} is in no layer: add it to LAYERS here and to the design's layers")


def _resolve(name: str) -> str:
    """The module ``name`` (a module, or an attribute of one) is found in."""
    while name not in MODULES:
        name = name.rsplit(".", 1)[0]
    return name


@functools.cache
def imports(module: str) -> frozenset[tuple[str, int, bool]]:
    """``(imported module, line, lazy)`` of every ``s2r_sysid`` import in ``module``, lazy
    ones (inside a function) included."""
    path = MODULES[module]
    here = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
    out = set()

    def visit(node, lazy):
        for child in ast.iter_child_nodes(node):
            inner = lazy or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
            names = []
            if isinstance(child, ast.Import):
                names = [a.name for a in child.names]
            elif isinstance(child, ast.ImportFrom):
                base = ".".join(here[:len(here) - child.level + 1] + [child.module or ""]).strip(".") \
                    if child.level else child.module
                names = [f"{base}.{a.name}" if f"{base}.{a.name}" in MODULES else base for a in child.names]
            for n in names:
                if n == "s2r_sysid" or n.startswith("s2r_sysid."):
                    out.add((_resolve(n), child.lineno, inner))
            visit(child, inner)

    visit(ast.parse(path.read_text(encoding="utf-8")), False)
    return frozenset(out)


def test_every_module_imports_only_its_layer_and_below():
    bad = []
    for module in sorted(MODULES):
        for target, line, lazy in sorted(imports(module)):
            if target == "s2r_sysid" or target == module:
                continue
            if module == "s2r_sysid":
                ok = target in PACKAGE_IMPORTS
            else:
                ok = layer(target) <= layer(module)
            if not ok:
                bad.append(f"{MODULES[module].relative_to(ROOT)}:{line}: {module} imports {target}"
                           f"{' (lazily)' if lazy else ''}, a layer above it")
    assert not bad, "\n".join(bad)
    assert not imports("s2r_sysid.sim.registration")


def test_no_import_cycles():
    """No circle among the package's modules (lazy imports count as edges)."""
    graph = {m: {t for t, _, _ in imports(m) if t != m} for m in MODULES}
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    cycles = []

    def connect(v):  # Tarjan's strongly connected components
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                connect(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                cycles.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            connect(v)
    assert not cycles, "modules importing each other (directly or round a circle): " + "; ".join(
        " <-> ".join(c) for c in cycles)


_IMPORT_LAYERS = """
import importlib, json, sys
layers, modules, package_imports = json.loads(sys.argv[1])
import s2r_sysid
ours = lambda: {m for m in sys.modules if m == "s2r_sysid" or m.startswith("s2r_sysid.")}
base = ours()
found = {"package": sorted(base - {"s2r_sysid"}), "above": []}
for i, names in enumerate(layers):
    for m in modules:
        if m.split(".")[1] in names:
            importlib.import_module(m)
    for m in sorted(ours() - base):
        top = m.split(".")[1]
        at = next(j for j, n in enumerate(layers) if top in n)
        if at > i:
            found["above"].append(f"importing the layers up to {'/'.join(names)} loaded {m}")
print(json.dumps(found))
"""


def test_each_layer_imports_without_the_layers_above():
    """In a fresh interpreter, import every module layer by layer from the ground floor up:
    after each layer, nothing of a layer above it is loaded (the CLI included)."""
    bottom_up = [list(names) for names in reversed(LAYERS)]
    mods = sorted(m for m in MODULES if m != "s2r_sysid" and m != "s2r_sysid.__main__")
    arg = json.dumps([bottom_up, mods, list(PACKAGE_IMPORTS)])
    proc = subprocess.run([sys.executable, "-c", _IMPORT_LAYERS, arg], capture_output=True, text=True,
                          timeout=300, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    found = json.loads(proc.stdout.strip().splitlines()[-1])
    assert found["package"] == sorted(PACKAGE_IMPORTS)
    assert not found["above"], "\n".join(found["above"])
