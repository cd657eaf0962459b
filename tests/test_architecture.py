"""The dependency rule of the package docstring, checked on the source: the import graph of
`dctjax` has no cycle, and the generic hybrid engine imports nothing of the DCT model."""

import ast
import pathlib

import dctjax

SRC = pathlib.Path(dctjax.__file__).parent
ENGINE = {"_custom_types", "_network", "_solvers", "_friction", "_hybrid"}
"""The generic engine: lumped networks, solvers, friction laws, the phase-scan hybrid solve."""


def _graph() -> dict[str, set[str]]:
    """Module -> the package modules it imports (at module level or inside functions)."""
    graph = {}
    for path in SRC.glob("*.py"):
        deps = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.level == 1:
                if node.module:
                    deps.add(node.module.split(".")[0])
                else:
                    deps.update(a.name for a in node.names)
        graph[path.stem] = {d for d in deps if (SRC / f"{d}.py").exists()}
    return graph


def test_import_graph_has_no_cycle():
    graph, state, cycles = _graph(), {}, []

    def visit(node, stack):
        state[node] = "open"
        stack.append(node)
        for dep in sorted(graph[node]):
            if state.get(dep) == "open":
                cycles.append(stack[stack.index(dep) :] + [dep])
            elif dep not in state:
                visit(dep, stack)
        stack.pop()
        state[node] = "done"

    for node in sorted(graph):
        if node not in state:
            visit(node, [])
    assert not cycles, cycles


def test_engine_imports_nothing_of_the_model():
    graph = _graph()
    for module in ENGINE:
        assert graph[module] <= ENGINE, (module, graph[module] - ENGINE)


def test_package_docstring_states_the_rule():
    assert "the engine knows no component" in dctjax.__doc__
