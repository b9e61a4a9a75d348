"""Every function and class named in the "Equation → function" table of docs/assumptions.md
exists (imported from the module the table names)."""

import importlib
import re
from pathlib import Path

import pytest

ASSUMPTIONS = Path(__file__).resolve().parents[1] / "docs" / "assumptions.md"


def table_names() -> list[str]:
    text = ASSUMPTIONS.read_text(encoding="utf-8")
    section = text.split("## Equation → function", 1)[1].split("\n## ", 1)[0]
    rows = [line for line in section.splitlines() if line.startswith("| ")][2:]
    return [name for row in rows for name in re.findall(r"`([\w.]+)`", row.split("|")[3])]


def test_the_table_names_something_for_every_equation() -> None:
    text = ASSUMPTIONS.read_text(encoding="utf-8").split("## Equation → function", 1)[1]
    for eq in ("Eq. 1", "Eq. 2", "Eq. 3", "Eq. 6, 7", "Eq. 8", "Eq. 9", "Table 1", "Λ_j", "E_m"):
        assert f"| {eq} |" in text, eq
    assert len(table_names()) >= 20


@pytest.mark.parametrize("dotted", table_names())
def test_every_name_of_the_table_exists(dotted: str) -> None:
    module_name, _, attr = dotted.rpartition(".")
    module = importlib.import_module(module_name)
    assert callable(getattr(module, attr)), dotted
