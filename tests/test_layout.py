"""The package's shape, read from the source with ``ast`` (nothing is imported): no import cycle
among the project's modules, no file or function too long, and the layers only import downwards.

Layers (bottom to top): problem -> qp -> solvers -> sqp (the optimiser layer) -> layer (mpc,
nonlinear, solve, functional, jacobians, result, presets) -> learning -> cases. The rules are data (``LAYER_RULES``), keyed by folder or module: a module in a
folder that no rule names is unconstrained, so the checks run on the flat layout as well as on the
layered one. ``KNOWN_*`` list today's offenders by module basename (so they match in either layout):
a new offender fails, and so does an entry that no longer offends (delete it when it is fixed).
"""
from __future__ import annotations
# relayout: leave (this file names the layered layout; the move script must not rewrite it)

import ast
import os
from typing import Dict, List, Optional, Set, Tuple

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PACKAGES = ("torch_rlmpc", "experiments")
LIBRARY = "torch_rlmpc"
MAX_FILE_LINES = 600
MAX_FUNCTION_LINES = 100

# importer prefix -> forbidden import prefixes (a prefix matches the module itself and what is under it)
THE_LAYER = tuple(f"torch_rlmpc.{m}" for m in ("mpc", "solve", "functional", "jacobians", "result", "presets"))
"""The module layer: what the user calls (ParametricMPC, the functional API, the results it returns)."""

LAYER_RULES: Dict[str, Tuple[str, ...]] = {
    "torch_rlmpc": ("experiments",),
    # qp/ builds the QPs and checks KKT points; solvers/ solves them (reached from qp only through
    # a backend object handed in, never by an import)
    "torch_rlmpc.qp": ("torch_rlmpc.solvers", "torch_rlmpc.learning", "torch_rlmpc.cases", "torch_rlmpc.sqp",
                       "torch_rlmpc.nonlinear") + THE_LAYER,
    "torch_rlmpc.solvers": ("torch_rlmpc.learning", "torch_rlmpc.cases", "torch_rlmpc.sqp",
                            "torch_rlmpc.nonlinear") + THE_LAYER,
    # the optimiser layer: above the QP layer and its backends, below the modules that use it (its
    # SQPResult extends the layer's result type, the one module of the layer it may import)
    "torch_rlmpc.sqp": ("torch_rlmpc.learning", "torch_rlmpc.cases", "torch_rlmpc.nonlinear")
                       + tuple(m for m in THE_LAYER if m != "torch_rlmpc.result"),
    **{f"torch_rlmpc.{m}": ("torch_rlmpc.learning", "torch_rlmpc.cases")
       for m in ("mpc", "nonlinear", "functional", "jacobians", "result")},
    "torch_rlmpc.learning": ("torch_rlmpc.cases",),
}

# today's offenders, by module basename; each entry is to be deleted when the offence is gone
KNOWN_CYCLES: Set[frozenset] = set()
KNOWN_LAYER_BREAKS: Set[Tuple[str, str]] = set()
KNOWN_LONG_FILES: Set[str] = set()
KNOWN_LONG_FUNCTIONS: Set[Tuple[str, str]] = set()


class Module:
    def __init__(self, name: str, path: str, is_pkg: bool):
        self.name, self.path, self.is_pkg = name, path, is_pkg
        with open(path, encoding="utf-8") as fh:
            self.src = fh.read()
        self.tree = ast.parse(self.src, filename=path)

    @property
    def base(self) -> str:
        return self.name.rsplit(".", 1)[-1]


def _modules() -> Dict[str, Module]:
    out = {}
    for pkg in PACKAGES:
        for d, dirs, files in os.walk(os.path.join(ROOT, pkg)):
            dirs[:] = sorted(x for x in dirs if x != "__pycache__")
            for f in sorted(files):
                if f.endswith(".py"):
                    path = os.path.join(d, f)
                    name = os.path.relpath(path, ROOT)[:-3].replace(os.sep, ".")
                    is_pkg = name.endswith(".__init__")
                    name = name[: -len(".__init__")] if is_pkg else name
                    out[name] = Module(name, path, is_pkg)
    return out


MODULES = _modules()


def _resolve(mod: Module, node: ast.ImportFrom) -> Optional[str]:
    if node.level == 0:
        return node.module
    base = mod.name.split(".") if mod.is_pkg else mod.name.split(".")[:-1]
    if node.level - 1 > len(base):
        return None
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else [])) or None


def _project(name: Optional[str]) -> Optional[str]:
    """The project module an imported dotted name is (its longest prefix that is a module)."""
    parts = (name or "").split(".")
    for i in range(len(parts), 0, -1):
        head = ".".join(parts[:i])
        if head in MODULES:
            return head
    return None


def _imports(mod: Module) -> List[Tuple[str, int]]:
    """(project module, line) for every import statement anywhere in the file (function level too)."""
    out = []
    for node in ast.walk(mod.tree):
        if isinstance(node, ast.Import):
            out += [(t, node.lineno) for t in (_project(a.name) for a in node.names) if t]
        elif isinstance(node, ast.ImportFrom):
            base = _resolve(mod, node)
            if not base or not _project(base):
                continue
            for a in node.names:
                sub = f"{base}.{a.name}"
                t = sub if sub in MODULES else _project(base)
                out.append((t, node.lineno))
    return out


GRAPH: Dict[str, Dict[str, int]] = {}
for _m in MODULES.values():
    for _t, _line in _imports(_m):
        if _t != _m.name:
            GRAPH.setdefault(_m.name, {}).setdefault(_t, _line)


def _cycles() -> List[List[str]]:
    """Strongly connected components with more than one module (Tarjan, iterative)."""
    index: Dict[str, int] = {}
    low: Dict[str, int] = {}
    on, stack, out = set(), [], []
    counter = [0]

    def strong(v):
        work = [(v, iter(sorted(GRAPH.get(v, {}))))]
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        while work:
            node, it = work[-1]
            for w in it:
                if w not in index:
                    index[w] = low[w] = counter[0]
                    counter[0] += 1
                    stack.append(w)
                    on.add(w)
                    work.append((w, iter(sorted(GRAPH.get(w, {})))))
                    break
                if w in on:
                    low[node] = min(low[node], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[node])
                if low[node] == index[node]:
                    comp = []
                    while True:
                        w = stack.pop()
                        on.discard(w)
                        comp.append(w)
                        if w == node:
                            break
                    if len(comp) > 1:
                        out.append(sorted(comp))

    for v in sorted(MODULES):
        if v not in index:
            strong(v)
    return out


def _cycle_through(start: str, inside: Set[str]) -> List[str]:
    """A shortest cycle through ``start`` inside a component (BFS), as [start, ..., start]; [] if none."""
    prev: Dict[str, Optional[str]] = {start: None}
    frontier = [start]
    while frontier:
        nxt = []
        for v in frontier:
            for w in sorted(GRAPH.get(v, {})):
                if w == start:
                    path = [v]
                    while prev[path[-1]] is not None:
                        path.append(prev[path[-1]])
                    return path[::-1] + [start]
                if w in inside and w not in prev:
                    prev[w] = v
                    nxt.append(w)
        frontier = nxt
    return []


def _describe(comp: List[str], most: int = 6) -> str:
    """The component's distinct shortest cycles (one through each module), shortest first."""
    cycles, seen = [], set()
    for m in comp:
        c = _cycle_through(m, set(comp))
        key = frozenset(zip(c, c[1:]))
        if c and key not in seen:
            seen.add(key)
            cycles.append(c)
    cycles.sort(key=len)
    lines = [" -> ".join(f"{a} ({os.path.relpath(MODULES[a].path, ROOT)}:{GRAPH[a][b]})" for a, b in zip(c, c[1:]))
             + f" -> {c[-1]}" for c in cycles[:most]]
    return f"{len(comp)} modules in one cycle: " + ", ".join(comp) + "\n  " + "\n  ".join(lines)


def _within(name: str, prefix: str) -> bool:
    return name == prefix or name.startswith(prefix + ".")


def _layer_breaks() -> List[Tuple[str, str, str]]:
    out = []
    for a, targets in sorted(GRAPH.items()):
        for key, forbidden in LAYER_RULES.items():
            if not _within(a, key):
                continue
            for b, line in sorted(targets.items()):
                for f in forbidden:
                    if _within(b, f) and not _within(a, f):
                        out.append((a, b, f"{os.path.relpath(MODULES[a].path, ROOT)}:{line} imports {b} "
                                          f"(rule {key} -/-> {f})"))
    return out


def _library() -> List[Module]:
    return [m for n, m in sorted(MODULES.items()) if _within(n, LIBRARY)]


def _functions(mod: Module):
    def walk(node, prefix):
        for c in ast.iter_child_nodes(node):
            if isinstance(c, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                q = prefix + c.name
                if not isinstance(c, ast.ClassDef):
                    yield q, c.lineno, c.end_lineno - c.lineno + 1
                yield from walk(c, q + ".")
            else:
                yield from walk(c, prefix)
    yield from walk(mod.tree, "")


def _long_files() -> Dict[str, str]:
    return {m.base: f"{os.path.relpath(m.path, ROOT)}: {len(m.src.splitlines())} lines" for m in _library()
            if len(m.src.splitlines()) > MAX_FILE_LINES}


def _long_functions() -> Dict[Tuple[str, str], str]:
    return {(m.base, q): f"{m.name}.{q} ({os.path.relpath(m.path, ROOT)}:{line}): {n} lines"
            for m in _library() for q, line, n in _functions(m) if n > MAX_FUNCTION_LINES}


# ---------------------------------------------------------------------------------------------------
def test_the_graph_sees_the_package():
    assert "torch_rlmpc" in MODULES and "torch_rlmpc.mpc" in MODULES
    assert GRAPH.get("torch_rlmpc.mpc"), "mpc.py imports project modules: the resolver must see them"


def test_no_import_cycle():
    new = [c for c in _cycles() if frozenset(n.rsplit(".", 1)[-1] for n in c) not in KNOWN_CYCLES]
    assert not new, "import cycles (function-level imports counted):\n" + "\n".join(_describe(c) for c in new)


def test_layers_import_downwards():
    new = [msg for a, b, msg in _layer_breaks()
           if (a.rsplit(".", 1)[-1], b.rsplit(".", 1)[-1]) not in KNOWN_LAYER_BREAKS]
    assert not new, "upward imports:\n" + "\n".join(new)


def test_no_long_file():
    new = {k: v for k, v in _long_files().items() if k not in KNOWN_LONG_FILES}
    assert not new, f"library files over {MAX_FILE_LINES} lines:\n" + "\n".join(new.values())


def test_no_long_function():
    new = {k: v for k, v in _long_functions().items() if k not in KNOWN_LONG_FUNCTIONS}
    assert not new, f"library functions over {MAX_FUNCTION_LINES} lines:\n" + "\n".join(new.values())


def test_known_offenders_are_still_offenders():
    """Each KNOWN_* entry must still offend: delete the entries that a fix made stale."""
    cycles = {frozenset(n.rsplit(".", 1)[-1] for n in c) for c in _cycles()}
    breaks = {(a.rsplit(".", 1)[-1], b.rsplit(".", 1)[-1]) for a, b, _ in _layer_breaks()}
    stale = ([f"KNOWN_CYCLES {sorted(c)}" for c in KNOWN_CYCLES if not any(c <= big for big in cycles)]
             + [f"KNOWN_LONG_FILES {f}" for f in KNOWN_LONG_FILES - set(_long_files())]
             + [f"KNOWN_LONG_FUNCTIONS {f}" for f in KNOWN_LONG_FUNCTIONS - set(_long_functions())])
    # a layer rule only binds once its folders exist: a KNOWN_LAYER_BREAKS entry is stale only then
    if any(_within(n, "torch_rlmpc.solvers") for n in MODULES):
        stale += [f"KNOWN_LAYER_BREAKS {b}" for b in KNOWN_LAYER_BREAKS - breaks]
    assert not stale, "stale entries (the offence is gone: delete them):\n" + "\n".join(stale)
