"""Check the import graph: no cycle, and no import from a lower layer up to a higher one.

    python -m tools.check_layers          # prints the layers, then every violation; exit 1 if any

Every import counts, at the top of a module or inside a function (a lazy import is still a
dependency), `if TYPE_CHECKING:` ones too. The layers, lowest first, are `LAYERS` below: a
module may import from its own layer and the ones under it. Modules of one layer that are
separate processes (`world` and `agent`) must not import each other either. The README's
"Layout" section describes the same layers.
"""

from __future__ import annotations

import ast
import sys
from collections.abc import Iterable
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("flowfl", "world", "agent", "tools")

#: Lowest first. Each entry: the module prefixes that make up the layer.
LAYERS: tuple[tuple[str, ...], ...] = (
    ("flowfl.errors", "flowfl.log", "flowfl.frames", "flowfl.jsonio"),
    ("flowfl.wire",),
    ("flowfl.config", "flowfl.config_checks", "flowfl.config_overrides"),
    ("flowfl.learning",),
    ("flowfl.rundir",),
    ("flowfl.viewer",),
    ("world", "agent"),
    ("flowfl.analysis",),
    ("flowfl.experiments",),
    ("flowfl.procs",),
    ("flowfl.bench",),
    ("flowfl.cli", "flowfl"),
    ("tools",),
)
#: Pairs of one layer that must not import each other: they run in different processes.
APART = (("world", "agent"),)


def module_name(path: Path, root: Path = ROOT) -> str:
    """`flowfl/learning/barrier.py` -> `flowfl.learning.barrier` (a package is its `__init__`)."""
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def modules(root: Path = ROOT) -> dict[str, Path]:
    """Every module of the project's packages, by name."""
    out: dict[str, Path] = {}
    for pkg in PACKAGES:
        for path in sorted((root / pkg).rglob("*.py")):
            out[module_name(path, root)] = path
    return out


def imports(name: str, path: Path, known: Iterable[str]) -> set[str]:
    """The project modules that module `name` imports, anywhere in its text."""
    known = set(known)
    tree = ast.parse(path.read_text(), str(path))
    is_pkg = path.name == "__init__.py"
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = name.split(".") if is_pkg else name.split(".")[:-1]
                anchor = anchor[: len(anchor) - (node.level - 1)]
                base = ".".join([*anchor, base] if base else anchor)
            # `from pkg import mod` names a module; `from mod import name` names the module itself
            targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in known else base for a in node.names]
        else:
            continue
        for t in targets:
            while t and t not in known:  # `import flowfl.wire.codec` -> the longest known prefix
                t = t.rpartition(".")[0]
            if t and t != name:
                out.add(t)
    return out


def layer_of(name: str) -> int:
    """The index in `LAYERS` of the longest prefix that matches `name`."""
    best, best_len = -1, -1
    for i, prefixes in enumerate(LAYERS):
        for p in prefixes:
            if (name == p or name.startswith(p + ".")) and len(p) > best_len:
                best, best_len = i, len(p)
    if best < 0:
        raise SystemExit(f"{name}: in no layer of tools/check_layers.py LAYERS: add it there")
    return best


def top(name: str) -> str:
    return name.split(".")[0]


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []
    counter = [0]

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(graph.get(v, ())):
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

    sys.setrecursionlimit(10_000)
    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def check(root: Path = ROOT) -> tuple[dict[str, set[str]], list[str]]:
    """The import graph and every violation, as one line each."""
    mods = modules(root)
    graph = {name: imports(name, path, mods) for name, path in mods.items()}
    problems: list[str] = []
    for a, targets in sorted(graph.items()):
        la = layer_of(a)
        for b in sorted(targets):
            lb = layer_of(b)
            if lb > la:
                problems.append(f"upward: {a} (layer {la}) imports {b} (layer {lb})")
            for x, y in APART:
                if {top(a), top(b)} == {x, y}:
                    problems.append(f"apart: {a} imports {b} ({x} and {y} are separate processes)")
    for comp in cycles(graph):
        problems.append("cycle: " + " <-> ".join(comp))
    return graph, problems


def main(argv: list[str] | None = None) -> int:
    graph, problems = check()
    edges = sum(len(v) for v in graph.values())
    print(f"{len(graph)} modules, {edges} imports between them; layers, lowest first:")
    for i, prefixes in enumerate(LAYERS):
        print(f"  {i:2d}  {', '.join(prefixes)}")
    for line in problems:
        print(line)
    print(f"{len(problems)} problem(s)" if problems else "no cycle, no upward import")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
