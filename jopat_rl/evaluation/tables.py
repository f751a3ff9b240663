"""Markdown tables: the one writer every report uses (:func:`markdown_table`), and the paper's Table-1
layout on it (:func:`suite_table`, success rates per LIBERO suite, one row per method)."""

from __future__ import annotations

from typing import Iterable, Mapping, Sequence

__all__ = ["TABLE1_COLUMNS", "markdown_table", "suite_table"]

TABLE1_COLUMNS = ("Spatial", "Object", "Goal", "Long")


def markdown_table(header: Sequence[str], rows: Iterable[Sequence[object]], left: int = 1) -> str:
    """A Markdown table: ``header``, then one line per row of cells (each written with ``str``); the first
    ``left`` columns are left-aligned (names), the others right-aligned (numbers).

    >>> print(markdown_table(["Task", "SR"], [["reach", "0.90"], ["push", "0.50"]]))
    | Task | SR |
    |---|---:|
    | reach | 0.90 |
    | push | 0.50 |
    """
    sep = "|" + "---|" * left + "---:|" * (len(header) - left)
    return "\n".join(["| " + " | ".join(header) + " |", sep, *("| " + " | ".join(map(str, r)) + " |" for r in rows)])


def suite_table(rows: Mapping[str, Mapping[str, float]], columns: Sequence[str] = TABLE1_COLUMNS) -> str:
    """Markdown table in the layout of the paper's Table 1: one row per method,
    one SR column per suite, then the unweighted ``Average`` of those columns.

    Missing suites are shown as ``-`` and left out of the average.

    >>> print(suite_table({"JOPAT": {"Spatial": 0.9, "Object": 0.8, "Goal": 0.7, "Long": 0.6}}))
    | Method | Spatial SR | Object SR | Goal SR | Long SR | Average SR |
    |---|---:|---:|---:|---:|---:|
    | JOPAT | 90.0 | 80.0 | 70.0 | 60.0 | 75.0 |
    """
    body = []
    for method, rates in rows.items():
        present = [rates[c] for c in columns if c in rates and rates[c] == rates[c]]
        cells = [f"{100 * rates[c]:.1f}" if c in rates and rates[c] == rates[c] else "-" for c in columns]
        body.append([method, *cells, f"{100 * sum(present) / len(present):.1f}" if present else "-"])
    return markdown_table(["Method", *(f"{c} SR" for c in columns), "Average SR"], body)
