"""The layout and dependency rule of the package docstring, checked on the source: the import
graph of `dctjax` has no cycle, each layer imports only from the layers above it, and the
generic hybrid engine imports nothing of the DCT model."""

import ast
import pathlib

import dctjax

SRC = pathlib.Path(dctjax.__file__).parent
LAYERS = [
    {"_custom_types", "_parameter", "_validate", "_overrides", "_xla", "_output"},
    {"hybrid"},
    {"components"},
    {"dct", "rigs"},
    {"_simulate"},
    {"analysis"},
    {"jobs"},
    {"_cli"},
]
"""The layers of the package docstring, in order: a module may import from its own layer and
the layers before it."""


def _module_name(path: pathlib.Path) -> str:
    parts = list(path.relative_to(SRC).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _graph() -> dict[str, set[str]]:
    """Module (dotted, relative to dctjax) -> the package modules it imports (at module level
    or inside functions)."""
    graph = {}
    for path in SRC.rglob("*.py"):
        name = _module_name(path)
        package = name.split(".")[:-1] if path.name != "__init__.py" else name.split(".")
        package = [p for p in package if p]
        deps = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.level >= 1:
                base = package[: len(package) - (node.level - 1)]
                mod = base + (node.module.split(".") if node.module else [])
                deps.add(".".join(mod))
                # `from .pkg import _module` imports a module; `from .mod import name` does not
                # (names that are not modules are dropped below).
                deps.update(".".join(mod + [a.name]) for a in node.names)
            elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith("dctjax."):
                mod = node.module.removeprefix("dctjax.")
                deps.add(mod)
                deps.update(f"{mod}.{a.name}" for a in node.names)
        known = {_module_name(p) for p in SRC.rglob("*.py")}
        # The package root is the API facade that imports every layer; a lazy `from .. import
        # __version__` inside a function is not a dependency of the layering.
        graph[name] = {d for d in deps if d in known and d not in (name, "")}
    return graph


def _layer(module: str) -> int:
    top = module.split(".")[0]
    for i, layer in enumerate(LAYERS):
        if top in layer:
            return i
    raise AssertionError(f"{module}: in no layer of the package docstring")


def test_every_module_is_in_a_layer():
    for module in _graph():
        if module:  # the package's own __init__ re-exports the API and is outside the layers
            _layer(module)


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


def test_each_layer_imports_only_from_layers_above_it():
    bad = [
        (module, dep)
        for module, deps in _graph().items()
        if module
        for dep in deps
        if dep and _layer(dep) > _layer(module)
    ]
    assert not bad, bad


def test_engine_imports_nothing_of_the_model():
    for module, deps in _graph().items():
        if module.startswith("hybrid"):
            assert all(_layer(d) <= _layer("hybrid") for d in deps), (module, deps)


def test_the_graph_sees_the_imports():
    """The parser is not vacuous: known edges of each kind are found."""
    graph = _graph()
    assert "hybrid._network" in graph["hybrid._solve"]  # from ._network import ...
    assert "components._synchroniser" in graph["dct._powertrain"]  # from ..components import _x
    assert "dct._powertrain" in graph["analysis._metrics"]


def test_package_docstring_states_the_rule():
    assert "the engine knows no component" in dctjax.__doc__
    for layer in LAYERS:
        for name in layer:
            assert f"`{name}" in dctjax.__doc__, name


EXTENDED_CONCRETE = {"Parameters", "ShiftSchedule"}
"""Concrete classes that others extend: `Parameters`, the base of every parameter module (it
only validates declared fields), and `ShiftSchedule`, whose ramp fields `ProfileSchedule`
inherits (the metrics and constraints read them by name)."""


def test_components_follow_the_abstract_final_pattern():
    """An equinox Module of the package is abstract (named Abstract*) or final (not subclassed
    in the package), apart from `EXTENDED_CONCRETE`."""
    import importlib
    import inspect

    import equinox as eqx

    classes = {}
    for path in SRC.rglob("_*.py"):
        if path.name == "__init__.py":
            continue
        module = importlib.import_module("dctjax." + _module_name(path))
        for cls in vars(module).values():
            if (
                inspect.isclass(cls)
                and issubclass(cls, eqx.Module)
                and cls.__module__ == module.__name__
            ):
                classes[cls.__qualname__] = cls
    assert {"AbstractClutch", "AbstractController", "AbstractSynchroniser"} <= set(classes)
    for name, cls in classes.items():
        for base in cls.__mro__[1:]:
            if base.__module__.startswith("dctjax.") and base.__name__ in classes:
                assert base.__name__.startswith("Abstract") or base.__name__ in EXTENDED_CONCRETE, (
                    f"{name} subclasses the concrete {base.__name__}"
                )


OUTPUT_WRITERS = {
    "analysis._report",
    "analysis._reproduce",
    "jobs._calibrate",
    "jobs._calibrate_data",
    "jobs._compare_friction",
    "jobs._manoeuvres",
    "jobs._montecarlo",
}
"""Modules that write a job's output folder or files: each goes through the shared output
module (`_output`)."""

FOLDER_MACHINERY = ("mkdtemp", "mkstemp", "os.rename", "os.replace", "shutil.rmtree", "csv.writer")
"""What an output folder or a CSV writer is built from; only `_output` may use it."""


def test_jobs_write_through_the_shared_output_module():
    graph = _graph()
    for module in OUTPUT_WRITERS:
        assert "_output" in graph[module], f"{module} does not import _output"
    for path in SRC.rglob("*.py"):
        name = _module_name(path)
        if name == "_output":
            continue
        text = path.read_text()
        used = [m for m in FOLDER_MACHINERY if m in text]
        assert not used, f"{name} builds its own output folder or writer: {used}"


NO_LOCAL_IMPORTS = (
    "_cli",
    "jobs._montecarlo",
    "jobs._calibrate",
    "jobs._calibrate_data",
    "jobs._manoeuvres",
)
OPTIONAL_EXTRAS = {"asammdf", "pyarrow", "pyarrow.parquet", "cmaes"}


def test_no_import_inside_a_function_but_the_optional_extras():
    for path in SRC.rglob("*.py"):
        name = _module_name(path)
        if not name.startswith(NO_LOCAL_IMPORTS):
            continue
        for fn in ast.walk(ast.parse(path.read_text())):
            if not isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
                continue
            for node in ast.walk(fn):
                if isinstance(node, ast.Import):
                    mods = {a.name for a in node.names}
                elif isinstance(node, ast.ImportFrom):
                    mods = {node.module or ""} if node.level == 0 else {"." + (node.module or "")}
                else:
                    continue
                assert mods <= OPTIONAL_EXTRAS, f"{name}.{fn.name} imports {mods}"
