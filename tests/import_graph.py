"""The import graph of cellrt, drivers and fakes, from the source (every import statement, lazy ones
included, except those under `if TYPE_CHECKING:`), its cycles and its largest modules.

`python tests/import_graph.py` prints the figures; tests/test_architecture.py checks the rules.
"""

from __future__ import annotations

import ast
import sys
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("cellrt", "drivers", "fakes")


@dataclass
class Graph:
    modules: dict[str, Path]
    edges: dict[str, set[str]] = field(default_factory=dict)

    @property
    def n_edges(self) -> int:
        return sum(len(e) for e in self.edges.values())

    def cycles(self) -> list[list[str]]:
        """The strongly connected groups of more than one module (Tarjan)."""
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
            for w in sorted(self.edges[v]):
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

        old = sys.getrecursionlimit()
        sys.setrecursionlimit(max(old, 10_000))
        try:
            for v in sorted(self.modules):
                if v not in index:
                    visit(v)
        finally:
            sys.setrecursionlimit(old)
        return sorted(out)

    def sizes(self) -> list[tuple[int, str]]:
        return sorted(((len(p.read_text().splitlines()), name) for name, p in self.modules.items()), reverse=True)


def _type_checking_nodes(tree: ast.AST) -> set[int]:
    skip: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            for sub in node.body:
                skip.update(id(n) for n in ast.walk(sub))
    return skip


def build(root: Path = ROOT) -> Graph:
    modules: dict[str, Path] = {}
    for pkg in PACKAGES:
        for p in sorted((root / pkg).rglob("*.py")):
            name = ".".join(p.relative_to(root).with_suffix("").parts)
            modules[name.removesuffix(".__init__")] = p

    def resolve(name: str) -> str | None:
        while name and name not in modules:
            name = name.rpartition(".")[0]
        return name or None

    g = Graph(modules, {m: set() for m in modules})
    for name, path in modules.items():
        tree = ast.parse(path.read_text())
        skip = _type_checking_nodes(tree)
        package = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
        for node in ast.walk(tree):
            if id(node) in skip:
                continue
            targets: list[str | None] = []
            if isinstance(node, ast.Import):
                targets = [resolve(a.name) for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    base = ".".join(package[: len(package) - node.level + 1] + ([base] if base else []))
                for a in node.names:
                    sub = resolve(f"{base}.{a.name}") if base else None
                    targets.append(sub if sub is not None and sub == f"{base}.{a.name}" else resolve(base))
            for t in targets:
                if t is not None and t != name:
                    g.edges[name].add(t)
    return g


if __name__ == "__main__":
    g = build(Path(sys.argv[1]) if len(sys.argv) > 1 else ROOT)
    print(f"modules {len(g.modules)}, edges {g.n_edges}")
    cyc = g.cycles()
    print(f"cycles {len(cyc)}" + "".join(f"\n  {' <-> '.join(c)}" for c in cyc))
    print("largest: " + ", ".join(f"{n} ({lines})" for lines, n in g.sizes()[:6]))
