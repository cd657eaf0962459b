"""The README's examples run as written, and the documentation site builds.

- Every `sh` and `python` block of README.md runs, in a folder laid out like a fresh clone
  (the `.venv` of this interpreter, `optimise/`, `calibration/`), and must exit 0; a shell
  block must leave every `--out` folder it names with files in it. The blocks cheap enough
  for the default set are named in `CHEAP`; every other block is a slow test, so a block added
  to the README is run without an edit here. The one block not run is the two `make`
  commands: `make test` is this suite, and `make demo` is `dctjax demo`, whose studies the
  slow set runs one by one.
- `mkdocs build --strict` passes (warnings are errors: a broken link, a name the API reference
  cannot resolve), every public name of `dctjax` has its entry in the API reference, and
  every parameter its row in the generated parameter table.
"""

import ast
import html
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

import dctjax

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
README_MAX_LINES = 70
"""A landing page: one screen of a laptop (the rest is on the documentation site)."""
FENCE = re.compile(r"^```(\w*)\n(.*?)^```\s*$", re.M | re.S)

CHEAP: set[str] = set()
"""First lines of the README blocks that run in the default set: none. Even the cheapest, a
0.2 s cruise and the parameter list, is a subprocess with its own import and compile (~40 s of
one worker of the default set, measured with --durations on a quiet 2-core machine), and
tests/test_simulate_cruise.py runs the same cruise in-process; the slow set runs every block."""

NOT_RUN = "make demo"
"""First word pair of the one block not run (see the module docstring)."""

# mkdocs-material prints a notice about mkdocs' future on every build; it is not a warning of
# this site's build.
QUIET = {"NO_MKDOCS_2_WARNING": "1", "DISABLE_MKDOCS_2_WARNING": "true"}


def blocks(path: Path) -> list[tuple[str, str, int]]:
    """(language, code, line number) of every fenced block of the Markdown file `path`."""
    text = path.read_text(encoding="utf-8")
    return [
        (m.group(1), m.group(2), text.count("\n", 0, m.start()) + 1) for m in FENCE.finditer(text)
    ]


def readme_blocks() -> list[tuple[str, str, int]]:
    return blocks(README)


def _params():
    out = []
    for lang, code, line in readme_blocks():
        first = code.strip().splitlines()[0]
        if lang not in ("sh", "python") or first.startswith(NOT_RUN):
            continue
        marks = () if first in CHEAP else (pytest.mark.slow,)
        out.append(pytest.param(lang, code, id=f"{lang}-line{line}", marks=marks))
    return out


@pytest.fixture
def clone(tmp_path) -> Path:
    """A working folder laid out as the README assumes: a fresh clone after `make`."""
    (tmp_path / ".venv").symlink_to(sys.prefix)
    for name in ("optimise", "calibration"):
        (tmp_path / name).symlink_to(ROOT / name)
    return tmp_path


def test_readme_is_a_landing_page():
    lines = README.read_text(encoding="utf-8").splitlines()
    assert len(lines) <= README_MAX_LINES, f"README.md has {len(lines)} lines"
    blocks = readme_blocks()
    assert {"sh", "python"} <= {lang for lang, _, _ in blocks}
    not_run = [code for _, code, _ in blocks if code.strip().startswith(NOT_RUN)]
    assert len(not_run) == 1, "exactly one block (the two make commands) is not run"
    assert [ln.split()[:2] for ln in not_run[0].strip().splitlines()] == [
        ["make", "demo"],
        ["make", "test"],
    ]
    firsts = {code.strip().splitlines()[0] for _, code, _ in blocks}
    assert CHEAP <= firsts, f"CHEAP names blocks that are not in the README: {CHEAP - firsts}"


@pytest.mark.parametrize(("lang", "code"), _params())
def test_readme_block_runs(lang, code, clone):
    if lang == "sh":
        command = ["bash", "-euo", "pipefail", "-c", code]
    else:
        command = [sys.executable, "-c", code]
    env = {**os.environ, "MPLBACKEND": "Agg"}
    run = subprocess.run(command, cwd=clone, env=env, capture_output=True, text=True)
    assert run.returncode == 0, f"exit {run.returncode}\n{run.stdout[-3000:]}{run.stderr[-3000:]}"
    for out in re.findall(r"--out\s+(\S+)", code):
        folder = clone / out
        assert folder.is_dir() and any(folder.iterdir()), f"--out {out} was not written"


RUNNABLE_PAGES = ("docs/getting-started.md",)
"""Pages of the site whose Python blocks are whole programs (the others show fragments of
calls); each such block is a slow test."""


@pytest.mark.slow
@pytest.mark.parametrize(
    "code",
    [
        pytest.param(code, id=f"{Path(page).stem}-line{line}")
        for page in RUNNABLE_PAGES
        for lang, code, line in blocks(ROOT / page)
        if lang == "python"
    ],
)
def test_docs_python_block_runs(code, clone):
    env = {**os.environ, "MPLBACKEND": "Agg"}
    run = subprocess.run(
        [sys.executable, "-c", code], cwd=clone, env=env, capture_output=True, text=True
    )
    assert run.returncode == 0, f"exit {run.returncode}\n{run.stdout[-3000:]}{run.stderr[-3000:]}"


def public_names() -> set[str]:
    """The names `dctjax/__init__.py` binds without a leading underscore (its re-exports and
    assignments), read from its source, and `__all__` where it has one."""
    tree = ast.parse((ROOT / "src" / "dctjax" / "__init__.py").read_text(encoding="utf-8"))
    names = set(getattr(dctjax, "__all__", ()))
    for node in tree.body:
        if isinstance(node, ast.ImportFrom):
            names |= {a.asname or a.name for a in node.names}
        elif isinstance(node, ast.Assign):
            names |= {t.id for t in node.targets if isinstance(t, ast.Name)}
    return {n for n in names if not n.startswith("_")}


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Path:
    """The documentation site, built with `mkdocs build --strict`."""
    out = tmp_path_factory.mktemp("site")
    run = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(out)],
        cwd=ROOT,
        env={**os.environ, **QUIET},
        capture_output=True,
        text=True,
    )
    assert run.returncode == 0, (
        "mkdocs build --strict failed (the docs extra: pip install -e '.[docs]')\n"
        + run.stdout[-3000:]
        + run.stderr[-5000:]
    )
    return out


def test_api_reference_has_every_public_name(site):
    names = public_names()
    assert {"simulate", "Params", "SolverConfig", "optimise_shift", "monte_carlo"} <= names
    pages = "".join(p.read_text(encoding="utf-8") for p in (site / "reference").rglob("*.html"))
    missing = sorted(n for n in names if f'id="dctjax.{n}"' not in pages)
    assert not missing, f"public names without an entry in the API reference: {missing}"


def test_parameter_page_lists_every_parameter(site):
    page = html.unescape((site / "parameters" / "index.html").read_text(encoding="utf-8"))
    rows = dctjax.parameter_table(dctjax.Params())
    assert len(rows) > 50
    for row in rows:
        assert f"<code>{row['name']}</code>" in page, row["name"]
        assert row["source"] in page, (row["name"], row["source"])
    for name in dctjax.PARAMETER_SETS:
        assert f"<code>{name}</code>" in page


def test_every_notebook_is_a_tutorial(site):
    notebooks = sorted((ROOT / "notebooks").glob("*.ipynb"))
    assert notebooks
    for notebook in notebooks:
        assert (site / "tutorials" / notebook.stem / "index.html").is_file(), notebook.name


def test_pages_speak_of_the_project():
    """The README and the hand-written pages describe the project, not how it is organised."""
    pages = [README, *sorted((ROOT / "docs").rglob("*.md"))]
    word = re.compile(r"\b(issues? #?\d+|sessions?|the lead)\b", re.I)
    found = [
        f"{p.relative_to(ROOT)}: {m.group(0)}" for p in pages for m in word.finditer(p.read_text())
    ]
    assert not found, found
