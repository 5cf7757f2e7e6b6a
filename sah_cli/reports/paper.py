"""The paper's published figures (``paper_figures.csv`` in this package), for the report's paper columns.

One row per published number: ``table`` (the report table it feeds: 1 = interPlan per type, 2 =
splits x R / NR), ``planner`` (our planner config, empty for planners ``sah`` does not have),
``paper_row`` (the row's name in the paper), ``split``, ``column`` (table 1: ``overall`` or a
scenario type; table 2: the observation, ``interplan`` / ``reactive`` / ``nonreactive``), ``value``
and ``source`` (the paper's table and row). A "/" in the paper (not reported) has no row.
"""

from __future__ import annotations

import csv
import io
from dataclasses import dataclass
from importlib import resources

from sah_cli.types import SahError

FILE = "paper_figures.csv"
COLUMNS = ("table", "planner", "paper_row", "split", "column", "value", "source")


@dataclass(frozen=True)
class PaperFigure:
    value: float
    paper_row: str
    source: str


@dataclass(frozen=True)
class PaperFigures:
    """Lookups: ``table1[(planner, column)]`` and ``table2[(planner, split, observation)]``."""

    table1: dict[tuple[str, str], PaperFigure]
    table2: dict[tuple[str, str, str], PaperFigure]


def parse_paper_figures(text: str) -> PaperFigures:
    """Parse the figures file; SahError for a malformed file (a missing column, a bad number or
    table, a figure given twice)."""
    reader = csv.DictReader(io.StringIO(text))
    missing = [c for c in COLUMNS if c not in (reader.fieldnames or [])]
    if missing:
        raise SahError(f"{FILE}: missing column(s) {', '.join(missing)}")
    t1: dict[tuple[str, str], PaperFigure] = {}
    t2: dict[tuple[str, str, str], PaperFigure] = {}
    for line, r in enumerate(reader, 2):
        if not r["planner"]:
            continue  # a planner sah does not have: kept in the file as the paper prints it
        try:
            fig = PaperFigure(float(r["value"]), r["paper_row"], r["source"])
        except ValueError:
            raise SahError(f"{FILE} line {line}: value '{r['value']}' is not a number") from None
        if r["table"] == "1":
            key1 = (r["planner"], r["column"])
            if key1 in t1:
                raise SahError(f"{FILE} line {line}: a second table-1 figure for {key1}")
            t1[key1] = fig
        elif r["table"] == "2":
            key2 = (r["planner"], r["split"], r["column"])
            if key2 in t2:
                raise SahError(f"{FILE} line {line}: a second table-2 figure for {key2}")
            t2[key2] = fig
        else:
            raise SahError(f"{FILE} line {line}: table must be 1 or 2, got '{r['table']}'")
    return PaperFigures(t1, t2)


def load_paper_figures() -> PaperFigures:
    """The packaged figures file."""
    try:
        text = resources.files("sah_cli.reports").joinpath(FILE).read_text()
    except FileNotFoundError:
        raise SahError(f"sah_cli/reports/{FILE} is missing from the installation (package data)") from None
    return parse_paper_figures(text)
