"""The package map, enforced: an `ast` walk of every import in socnav_stream/ and exporters/.

Rules (docs/ARCHITECTURE.md, "Who may import whom"):
  * a package imports only packages of its own layer or lower ones, never a higher layer;
  * no import cycle between packages (same-layer imports are allowed, as long as they do not loop);
  * `zenoh` is imported only in bus/ and producer/, `torch` only in training/;
  * `socnav_stream.testing` is for tests: it imports layers 0-3 only, and nothing in the package imports it;
  * every exception class lives in `socnav_stream/errors.py` under `SocnavError` (old locations may re-export;
    private `_Signal` classes that never leave their module may stay there, but still derive from SocnavError).
Every import counts, also one inside a function or under `if TYPE_CHECKING:`: a late import hides a
dependency from import time, not from the design. A new package must be added to LAYERS first.
"""

from __future__ import annotations

import ast
import builtins
from dataclasses import dataclass
from functools import cache
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TREES = ("socnav_stream", "exporters")

# The package map (docs/ARCHITECTURE.md). Keys are the units imports are checked between: a subpackage or
# top-level module of socnav_stream ("__init__" is the package's own facade), or "exporters".
LAYERS: dict[str, int] = {
    # layer 0: vocabulary, formats and pure computation
    "errors": 0, "_paths": 0, "_argtypes": 0, "_progress": 0, "wire": 0, "spec": 0, "features": 0,
    # layer 1: storage, models, descriptions, simulation (no bus)
    "archive": 1, "sn26": 1, "context": 1, "scene": 1, "catalogue": 1, "sim": 1, "schemas": 1,
    # layer 2: everything Zenoh
    "bus": 2, "producer": 2,
    # layer 3: the services (Zenoh-free cores + services on bus.BusService)
    "aggregator": 3, "worker": 3,
    # layer 4: wiring, applications and offline tools
    "pipeline": 4, "exporters": 4, "cli": 4, "ratings": 4, "rating": 4, "training": 4, "evaluation": 4, "synth": 4,
    "__init__": 4, "__main__": 4,
}
TESTING = "testing"  # socnav_stream/testing.py: may import layers 0..TESTING_MAX, imported by no package module
TESTING_MAX = 3
ONLY_IN = {"zenoh": ("bus", "producer"), "torch": ("training",)}
BUILTIN_EXCEPTIONS = {name for name, v in vars(builtins).items()
                      if isinstance(v, type) and issubclass(v, BaseException)}


@dataclass(frozen=True)
class Import:
    path: Path  # the importing file, relative to ROOT
    line: int
    source: str  # unit of the importing module
    target: str  # imported module, dotted
    late: bool  # inside a function, an `if` (e.g. TYPE_CHECKING) or a `try` block

    def where(self) -> str:
        return f"{self.path}:{self.line} imports {self.target}" + (" (inside a function or block)" if self.late
                                                                    else "")


def _module_parts(path: Path) -> list[str]:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return parts[:-1] if parts[-1] == "__init__" else parts


def unit_of(dotted: str) -> str | None:
    """The unit of a dotted module name of ours, or None for third-party and standard-library modules."""
    parts = dotted.split(".")
    if parts[0] == "exporters":
        return "exporters"
    if parts[0] == "socnav_stream":
        return parts[1] if len(parts) > 1 else "__init__"
    return None


def _files() -> list[Path]:
    return sorted(p for tree in TREES for p in (ROOT / tree).rglob("*.py"))


def _source_unit(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return "exporters" if parts[0] == "exporters" else parts[1]


class _Walker(ast.NodeVisitor):
    def __init__(self, path: Path) -> None:
        self.path, self.depth, self.found = path, 0, []
        self.package = _module_parts(path) if path.name == "__init__.py" else _module_parts(path)[:-1]

    def _nested(self, node: ast.AST) -> None:
        self.depth += 1
        self.generic_visit(node)
        self.depth -= 1

    visit_FunctionDef = visit_AsyncFunctionDef = visit_If = visit_Try = _nested

    def _add(self, node: ast.stmt, target: str) -> None:
        rel = self.path.relative_to(ROOT)
        self.found.append(Import(rel, node.lineno, _source_unit(self.path), target, self.depth > 0))

    def visit_Import(self, node: ast.Import) -> None:
        for alias in node.names:
            self._add(node, alias.name)

    def visit_ImportFrom(self, node: ast.ImportFrom) -> None:
        if node.level:
            base = self.package[:len(self.package) - (node.level - 1)]
            target = ".".join(base + ([node.module] if node.module else []))
        else:
            target = node.module or ""
        if unit_of(target) != "__init__":
            self._add(node, target)
            return
        # `from socnav_stream import archive` imports that package; `from socnav_stream import load_table` the facade
        subs = [f"{target}.{a.name}" for a in node.names if unit_of(f"{target}.{a.name}") in (*LAYERS, TESTING)]
        for sub in subs:
            self._add(node, sub)
        if len(subs) < len(node.names):
            self._add(node, target)


@cache
def imports() -> tuple[Import, ...]:
    out: list[Import] = []
    for path in _files():
        walker = _Walker(path)
        walker.visit(ast.parse(path.read_text(encoding="utf-8"), str(path)))
        out += walker.found
    return tuple(out)


def _ours() -> list[tuple[Import, str]]:
    """Imports between two different units of ours, with the target's unit."""
    result = []
    for imp in imports():
        target = unit_of(imp.target)
        if target is not None and target != imp.source:
            result.append((imp, target))
    return result


def test_every_package_is_on_the_map():
    units = {_source_unit(p) for p in _files()}
    missing = sorted(units - set(LAYERS) - {TESTING})
    assert not missing, f"packages not in the package map, add them to LAYERS (and docs/ARCHITECTURE.md): {missing}"


def test_no_import_from_a_lower_layer_to_a_higher_one():
    bad = []
    for imp, target in _ours():
        if imp.source == TESTING or target == TESTING:
            continue  # own rules below
        src, dst = LAYERS.get(imp.source), LAYERS.get(target)
        if src is not None and dst is not None and dst > src:
            bad.append(f"{imp.where()}: {imp.source} (layer {src}) must not import {target} (layer {dst})")
    assert not bad, "imports against the layering:\n  " + "\n  ".join(bad)


def _cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one node (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(edges.get(v, ())):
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
                out.append(sorted(comp))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return out


def test_no_import_cycle_between_packages():
    edges: dict[str, set[str]] = {}
    witness: dict[tuple[str, str], Import] = {}
    for imp, target in _ours():
        edges.setdefault(imp.source, set()).add(target)
        witness.setdefault((imp.source, target), imp)
    cycles = _cycles(edges)
    lines = []
    for comp in cycles:
        members = set(comp)
        lines.append(" <-> ".join(comp) + ": " + "; ".join(
            witness[(a, b)].where() for a in comp for b in sorted(edges.get(a, ())) if b in members))
    assert not cycles, "import cycles between packages:\n  " + "\n  ".join(lines)


def test_zenoh_only_in_bus_and_producer_and_torch_only_in_training():
    bad = []
    for imp in imports():
        top = imp.target.split(".")[0]
        if top in ONLY_IN and imp.source not in ONLY_IN[top]:
            allowed = " and ".join(f"{u}/" for u in ONLY_IN[top])
            bad.append(f"{imp.where()}: `{top}` may be imported only in {allowed}")
    assert not bad, "\n  ".join(["third-party imports in the wrong place:", *bad])


def test_testing_helpers_stay_out_of_the_package():
    bad = []
    for imp, target in _ours():
        if imp.source == TESTING and LAYERS.get(target, 0) > TESTING_MAX:
            bad.append(f"{imp.where()}: testing may import layers 0-{TESTING_MAX} only, not {target} "
                       f"(layer {LAYERS[target]})")
        if target == TESTING:
            bad.append(f"{imp.where()}: socnav_stream.testing is for tests; the package must not depend on it")
    assert not bad, "\n  ".join(["testing helpers:", *bad])


def _classes() -> list[tuple[Path, ast.ClassDef, list[str]]]:
    out = []
    for path in _files():
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ClassDef):
                out.append((path.relative_to(ROOT), node, [ast.unparse(b).split(".")[-1] for b in node.bases]))
    return out


def test_every_exception_class_lives_in_errors_py_under_socnav_error():
    classes = _classes()
    errors_py = Path("socnav_stream/errors.py")
    ours = {n.name for p, n, _ in classes if p == errors_py}
    # exception classes by name, to a fixpoint: a class is one if a base is a built-in exception or one of ours
    known = set(BUILTIN_EXCEPTIONS) | ours
    changed = True
    while changed:
        changed = False
        for _, node, bases in classes:
            if node.name not in known and any(b in known for b in bases):
                known.add(node.name)
                changed = True
    under_socnav = {"SocnavError"}
    changed = True
    while changed:
        changed = False
        for _, node, bases in classes:
            if node.name not in under_socnav and any(b in under_socnav for b in bases):
                under_socnav.add(node.name)
                changed = True
    bad = []
    for path, node, _ in classes:
        if node.name not in known or node.name in BUILTIN_EXCEPTIONS:
            continue
        if node.name not in under_socnav:
            bad.append(f"{path}:{node.lineno} {node.name} does not derive from SocnavError")
        elif path != errors_py and not node.name.startswith("_"):
            bad.append(f"{path}:{node.lineno} {node.name} is defined outside socnav_stream/errors.py "
                       "(define it there; re-export it here if the old import must keep working)")
    assert not bad, "exception classes:\n  " + "\n  ".join(bad)


def test_the_checks_see_the_tree():
    # guards against a walk that silently finds nothing (wrong root, renamed package)
    found = imports()
    assert len(_files()) > 50 and len(found) > 300
    assert any(i.source == "bus" and i.target == "zenoh" for i in found)
    assert unit_of("socnav_stream.wire.keys") == "wire" and unit_of("exporters.cli") == "exporters"
    assert unit_of("numpy") is None
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
