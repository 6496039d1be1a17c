# Copyright 2026 egoallo_ros developers
#
# Licensed under the Apache License, Version 2.0 (the "License");
# you may not use this file except in compliance with the License.
# You may obtain a copy of the License at
#
#     http://www.apache.org/licenses/LICENSE-2.0
#
# Unless required by applicable law or agreed to in writing, software
# distributed under the License is distributed on an "AS IS" BASIS,
# WITHOUT WARRANTIES OR CONDITIONS OF ANY KIND, either express or implied.
# See the License for the specific language governing permissions and
# limitations under the License.

"""The package's layering, read from the source: which subpackage imports which.

Every import counts, also those inside functions (a lazy import still ties the layers), and
relative imports are resolved. The ranks are docs/architecture.md's picture: a module may import
only from its own subpackage or from one of a lower rank.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "egoallo_ros"

#: docs/architecture.md, bottom to top. Equal ranks may not import each other.
RANKS = {
    "geometry": 0, "body": 1, "io": 2, "model": 2, "motion": 2, "diffusion": 3, "viz": 3,
    "guidance": 4, "hands": 5, "pipeline": 6, "train": 6, "bench": 7,
    "nodes": 7, "soak": 8, "cli": 9,
}
#: Where rclpy and the generated ROS message packages may be imported.
ROS_USERS = {"nodes", "soak", "cli"}


def imported_modules(source: str, module: str) -> list[tuple[int, str]]:
    """(line, absolute module name) of every import in `source`, at any depth."""
    package = module.rsplit(".", 1)[0]
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[:len(package.split(".")) - (node.level - 1)]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module or ""
            # `from egoallo_ros import body` names a subpackage in the imported names.
            found += [(node.lineno, f"{name}.{alias.name}") for alias in node.names]
    return found


def subpackage(module: str) -> str | None:
    """The first component below `egoallo_ros` (a top-level module is its own), else None."""
    parts = module.split(".")
    return parts[1] if parts[0] == "egoallo_ros" and len(parts) > 1 else None


def package_imports() -> list[tuple[str, str, str]]:
    """(importing subpackage, imported subpackage or top-level name, 'file:line')."""
    edges = []
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(PACKAGE.parent)
        if rel.parts[1:] == ("__init__.py",):
            continue
        module = ".".join(rel.with_suffix("").parts)
        if path.name == "__init__.py":
            module += ".__init__"
        own = subpackage(module)
        for line, name in imported_modules(path.read_text(), module):
            target = subpackage(name) or name.split(".")[0]
            if target != own:
                edges.append((str(own), target, f"{rel}:{line}"))
    return edges


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of the directed graph, or None (depth-first search)."""
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return stack[stack.index(nxt):] + [nxt]
            if nxt not in state and (cycle := visit(nxt)) is not None:
                return cycle
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (cycle := visit(node)) is not None:
            return cycle
    return None


def test_reader_sees_imports_inside_functions_and_relative_ones() -> None:
    src = ("import os\n"
           "def f():\n"
           "    from egoallo_ros.nodes import urdf\n"
           "    from ..pipeline.stream import StreamConfig\n"
           "    from . import tf_tree\n")
    names = [n for _, n in imported_modules(src, "egoallo_ros.io.bags")]
    assert names == ["os", "egoallo_ros.nodes.urdf", "egoallo_ros.pipeline.stream.StreamConfig",
                     "egoallo_ros.io.tf_tree"]
    assert find_cycle({"io": {"nodes"}, "nodes": {"pipeline"}, "pipeline": {"io"}}) == [
        "io", "nodes", "pipeline", "io"]
    assert find_cycle({"io": {"body"}, "body": {"geometry"}}) is None


def test_subpackage_graph_is_acyclic() -> None:
    graph: dict[str, set[str]] = {}
    for src, dst, _ in package_imports():
        if dst in RANKS:
            graph.setdefault(src, set()).add(dst)
    assert set(graph) <= set(RANKS), f"subpackages missing from RANKS: {set(graph) - set(RANKS)}"
    assert find_cycle(graph) is None, f"import cycle: {' -> '.join(find_cycle(graph) or [])}"


def test_io_imports_neither_nodes_nor_pipeline() -> None:
    bad = [where for src, dst, where in package_imports()
           if src == "io" and dst in ("nodes", "pipeline")]
    assert not bad, bad


@pytest.mark.parametrize("layer", sorted(RANKS))
def test_no_layer_imports_a_higher_one(layer: str) -> None:
    bad = [f"{where} imports {dst}" for src, dst, where in package_imports()
           if src == layer and dst in RANKS and RANKS[dst] >= RANKS[layer]]
    assert not bad, bad


def test_ros_client_only_in_nodes_and_cli() -> None:
    bad = [f"{where} imports {dst}" for src, dst, where in package_imports()
           if src not in ROS_USERS and (dst == "rclpy" or dst.endswith("_msgs"))]
    assert not bad, bad
