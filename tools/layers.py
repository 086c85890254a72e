"""Check that the Rust core's modules and the Python package's subpackages import one way.

Rust: every `use crate::X` (and `crate::X::` path) in module M must name a module of a lower
layer than M's (or M itself). Python: the graph of module-level imports between opsim's
subpackages and top-level modules must have no cycle. Prints the layers and exits non-zero
on a violation.

    python tools/layers.py
"""

from __future__ import annotations

import ast
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CORE = ROOT / "crates" / "opsim-core" / "src"
# Lowest first; a module may use only modules of its own or an earlier layer.
RUST_LAYERS = [
    ["math"],
    ["error"],
    ["settings", "polar"],
    ["shape_match", "neighbors", "collision", "skinning", "polar_simd"],
    ["model"],
    ["verify", "state"],
    ["step"],
    ["contact"],
    ["op", "physical"],
    ["world"],
]


def rust_violations() -> list[str]:
    layer = {m: i for i, ms in enumerate(RUST_LAYERS) for m in ms}
    out = []
    for path in sorted(CORE.rglob("*.rs")):
        rel = path.relative_to(CORE)
        top = rel.parts[0].removesuffix(".rs")
        if top == "lib":
            continue
        if top not in layer:
            out.append(f"{rel}: module {top!r} has no layer in tools/layers.py")
            continue
        text = re.sub(r"//.*", "", path.read_text())
        for used in set(re.findall(r"crate::(\w+)", text)):
            if used in ("Vec3", "Mat3", "Quat", "Real", "Error", "Result"):
                continue  # re-exports of math and error
            if used not in layer:
                out.append(f"{rel}: uses unknown module crate::{used}")
            elif layer[used] > layer[top]:
                out.append(f"{rel}: {top} (layer {layer[top]}) uses {used} (layer {layer[used]})")
            elif layer[used] == layer[top] and used != top:
                out.append(f"{rel}: {top} uses {used} of the same layer")
    return out


def python_cycles() -> list[str]:
    pkg = ROOT / "python" / "opsim"
    unit = lambda p: p.relative_to(pkg).parts[0].removesuffix(".py")  # noqa: E731
    graph: dict[str, set[str]] = {}
    for path in pkg.rglob("*.py"):
        u = unit(path)
        graph.setdefault(u, set())
        tree = ast.parse(path.read_text())
        for node in tree.body:  # module level only: function-level imports are lazy on purpose
            if isinstance(node, ast.ImportFrom) and node.level > 0:
                base = path.parent
                for _ in range(node.level - 1):
                    base = base.parent
                target = base / (node.module or "").replace(".", "/")
                try:
                    t = target.relative_to(pkg).parts
                except ValueError:
                    continue
                if t and t[0] != u:
                    graph[u].add(t[0])
                elif not t:
                    for a in node.names:
                        if a.name != u:
                            graph[u].add(a.name)
    out, state = [], {}

    def visit(n, stack):
        state[n] = 1
        for m in sorted(graph.get(n, ())):
            if m not in graph:
                continue
            if state.get(m) == 1:
                out.append(" -> ".join(stack + [n, m]))
            elif not state.get(m):
                visit(m, stack + [n])
        state[n] = 2

    for n in sorted(graph):
        if not state.get(n):
            visit(n, [])
    return out


def main() -> int:
    bad = rust_violations() + [f"python import cycle: {c}" for c in python_cycles()]
    for i, ms in enumerate(RUST_LAYERS):
        print(f"layer {i}: {', '.join(ms)}")
    for b in bad:
        print("VIOLATION", b)
    print("one-way: ok" if not bad else f"{len(bad)} violations")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
