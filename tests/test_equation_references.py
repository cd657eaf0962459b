"""Each of the paper's equations implemented so far can be found in the code by its number."""

import pathlib
import re

SRC = pathlib.Path(__file__).resolve().parents[1] / "src" / "dctjax"


def _cited_equations() -> set[int]:
    text = "\n".join(p.read_text() for p in SRC.rglob("*.py"))
    cited: set[int] = set()
    for match in re.finditer(r"\beqs?\.?\s+((?:\d+(?:\s*-\s*\d+)?(?:,\s*|\s+and\s+)?)+)", text):
        for part in re.split(r",\s*|\s+and\s+", match.group(1)):
            if "-" in part:
                a, b = (int(x) for x in part.split("-"))
                cited.update(range(a, b + 1))
            elif part.strip().isdigit():
                cited.add(int(part))
    return cited


def test_equations_1_to_25_are_cited():
    missing = set(range(1, 26)) - _cited_equations()
    assert not missing, f"paper equations not cited in src/dctjax: {sorted(missing)}"
