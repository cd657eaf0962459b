"""The generated pages of the documentation site, written at build time (mkdocs-gen-files).

- `parameters.md`: every parameter of both parameter sets with value, unit, allowed range and
  source, from the parameter modules' field declarations (`dctjax.parameter_table`, what
  `dctjax params` prints), so that the page cannot drift from the code;
- `reference/`: the API reference, one page per layer of the package, with a mkdocstrings
  entry for every public name of `dctjax` (the names its `__init__` re-exports), found at
  build time, so that a new name appears without an edit here;
- `tutorials/`: one page per notebook `notebooks/*.ipynb`, its cells as written (not
  executed: the notebooks run as tests in the slow set);
- `benchmarks.md`, `optimise-studies.md`: the measurement logs `benchmarks/README.md` and
  `optimise/README.md`, where they are kept, copied as they are.
"""

import json
import re
import sys
import types
from pathlib import Path

import griffe
import mkdocs_gen_files

import dctjax

ROOT = Path(__file__).resolve().parent.parent

# Layers of the package in the order of its dependency rule (`dctjax.__init__`): a name is
# listed under the first layer, from the top, among the modules that hold it, since the layers
# below import (and may re-export) the names of the layers above.
LAYERS = (
    (
        "parameters",
        "Parameters, overrides and outputs",
        ("_parameter", "_overrides", "_validate", "_output"),
    ),
    ("engine", "Engine: networks, solver, friction laws", ("hybrid",)),
    ("components", "Components", ("components",)),
    ("dct", "The DCT model and the rigs", ("dct", "rigs")),
    ("simulate", "Scenarios and simulation", ("_simulate",)),
    ("analysis", "Analysis: metrics, modes, reproduction", ("analysis",)),
    ("jobs", "Jobs: optimise, calibrate, Monte-Carlo, friction bias", ("jobs",)),
)
OTHER = ("other", "Other names")


def public_names() -> list[str]:
    """The public names of `dctjax`: what it binds without a leading underscore, modules
    excluded."""
    return sorted(
        n
        for n, v in vars(dctjax).items()
        if not n.startswith("_") and not isinstance(v, types.ModuleType)
    )


def layer_of(name: str) -> tuple[str, str]:
    """(slug, title) of the layer whose modules hold `dctjax.<name>` (by identity)."""
    obj = getattr(dctjax, name)
    holders = {
        mod_name.split(".")[1]
        for mod_name, mod in list(sys.modules.items())
        if mod_name.startswith("dctjax.") and getattr(mod, name, None) is obj
    }
    for slug, title, parts in LAYERS:
        if holders & set(parts):
            return slug, title
    return OTHER


def summary_line(package: griffe.Module, name: str) -> str:
    """The first sentence of the docstring of `dctjax.<name>` (read as mkdocstrings reads it,
    so constants with a docstring below them have one too), or ""."""
    docstring = package[name].docstring
    paragraph = " ".join((docstring.value if docstring else "").split("\n\n")[0].split())
    return re.split(r"(?<=\.)\s+(?=[A-Z])", paragraph)[0]


def reference_pages() -> dict[str, str]:
    """reference/index.md, one page per layer, and the SUMMARY.md of the section."""
    package = griffe.load("dctjax", search_paths=[str(ROOT / "src")])
    grouped: dict[tuple[str, str], list[str]] = {}
    for name in public_names():
        grouped.setdefault(layer_of(name), []).append(name)
    order = [(slug, title) for slug, title, _ in LAYERS] + [OTHER]
    pages = {}
    index = [
        "# API reference",
        "",
        "Every public name of `dctjax` (`import dctjax; dctjax.NAME`), by the layer of the",
        "package that defines it, from the engine down to the jobs. The entries are the",
        "docstrings: they say what each takes and returns, with units and shapes.",
        "",
    ]
    summary = ["* [Overview](index.md)"]
    for slug, title in order:
        names = grouped.get((slug, title))
        if not names:
            continue
        body = [f"# {title}", ""]
        index += [f"## [{title}]({slug}.md)", "", "| name | summary |", "| --- | --- |"]
        for name in names:
            body += [f"::: dctjax.{name}", ""]
            line = summary_line(package, name).replace("|", "\\|")
            index.append(f"| [`{name}`]({slug}.md#dctjax.{name}) | {line} |")
        index.append("")
        pages[f"reference/{slug}.md"] = "\n".join(body)
        summary.append(f"* [{title}]({slug}.md)")
    pages["reference/index.md"] = "\n".join(index)
    pages["reference/SUMMARY.md"] = "\n".join(summary) + "\n"
    return pages


def _cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def _value(value) -> str:
    if isinstance(value, float):
        return f"{value:g}"
    if value and isinstance(value[0], list):
        return f"table {len(value)} x {len(value[0])} (below)"
    return ", ".join(f"{v:g}" for v in value)


def parameters_page() -> str:
    """Both parameter sets' values with unit, allowed range and source."""
    sets = {name: dctjax.parameter_table(make()) for name, make in dctjax.PARAMETER_SETS.items()}
    names = list(sets)
    default = sets[names[0]]
    others = {n: {r["name"]: r["value"] for r in rows} for n, rows in sets.items() if n != names[0]}
    lines = [
        "# Parameters",
        "",
        "Every value of the model lives in one place: the field declaration of its parameter",
        "module (`parameter(value, unit, source, range)`). This page is generated from those",
        "declarations when the site is built, as `dctjax params` prints them, so it is the",
        "public reference for every value, its unit, its allowed range and its source: a table",
        "of the paper (P.D. Walker and N. Zhang, Proc IMechE Part C, 2013), a section of the",
        "project's internal parameter notes (`parameters.md s.N`, where the paper is silent),",
        "or `estimate: reason`. A value that deviates from the notes says why in its source.",
        "",
        "Parameter sets: " + ", ".join(f"`{n}`" for n in names) + " (`dctjax.parameter_set(name)`,",
        '`--params NAME` on the command line, `parameter_set = "NAME"` in a `--config` TOML',
        "file). The value column is the `"
        + names[0]
        + "` set; a value of another set is shown where it differs. A `--set` name is the",
        "dotted name of the first column or its unique last part; a value outside its range is",
        "refused with a message naming the parameter and the range.",
        "",
        "| name | value | unit | range | source |",
        "| --- | --- | --- | --- | --- |",
    ]
    tables = []
    for row in default:
        shown = _value(row["value"])
        for other, values in others.items():
            if values.get(row["name"]) != row["value"]:
                shown += f" (`{other}`: {_value(values[row['name']])})"
        lines.append(
            f"| `{row['name']}` | {shown} | {_cell(row['unit'])} | {_cell(row['range'])} "
            f"| {_cell(row['source'])} |"
        )
        if isinstance(row["value"], list) and row["value"] and isinstance(row["value"][0], list):
            tables.append(row)
    for row in tables:
        lines += ["", f"## `{row['name']}` ({row['unit']})", ""]
        value = row["value"]
        lines += ["| row | " + " | ".join(str(j) for j in range(len(value[0]))) + " |"]
        lines += ["| --- " * (len(value[0]) + 1) + "|"]
        lines += [f"| {i} | " + " | ".join(f"{v:g}" for v in r) + " |" for i, r in enumerate(value)]
    return "\n".join(lines) + "\n"


def notebook_page(path: Path) -> str:
    """A notebook's cells as Markdown: the text cells as written, the code cells as Python."""
    notebook = json.loads(path.read_text(encoding="utf-8"))
    parts = []
    for cell in notebook["cells"]:
        source = "".join(cell["source"]).strip()
        if not source:
            continue
        parts.append(source if cell["cell_type"] == "markdown" else f"```python\n{source}\n```")
    parts.append(
        f"*This page is the notebook `notebooks/{path.name}` of the repository, shown without"
        " its outputs; run it with Jupyter from the repository root (the slow test set"
        " executes every notebook).*"
    )
    return "\n\n".join(parts) + "\n"


def tutorial_pages() -> dict[str, str]:
    """tutorials/index.md, one page per notebook, and the SUMMARY.md of the section."""
    pages = {}
    index = [
        "# Tutorials",
        "",
        "One notebook per job, in `notebooks/` of the repository; each is short enough to run",
        "on a laptop's CPU and is executed as a test.",
        "",
    ]
    summary = ["* [Overview](index.md)"]
    for path in sorted((ROOT / "notebooks").glob("*.ipynb")):
        text = notebook_page(path)
        title = next(
            (line[2:].strip() for line in text.splitlines() if line.startswith("# ")), path.stem
        )
        pages[f"tutorials/{path.stem}.md"] = text
        index.append(f"- [{title}]({path.stem}.md) (`notebooks/{path.name}`)")
        summary.append(f"* [{title}]({path.stem}.md)")
    pages["tutorials/index.md"] = "\n".join(index) + "\n"
    pages["tutorials/SUMMARY.md"] = "\n".join(summary) + "\n"
    return pages


def pages() -> dict[str, str]:
    """Every generated page, by its path in the site's docs."""
    out = {"parameters.md": parameters_page()}
    out.update(reference_pages())
    out.update(tutorial_pages())
    out["benchmarks.md"] = (ROOT / "benchmarks" / "README.md").read_text(encoding="utf-8")
    out["optimise-studies.md"] = (ROOT / "optimise" / "README.md").read_text(encoding="utf-8")
    return out


for _path, _text in pages().items():
    with mkdocs_gen_files.open(_path, "w") as _f:
        _f.write(_text)
