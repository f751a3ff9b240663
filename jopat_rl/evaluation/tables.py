"""The paper's Table-1 layout: success rates per LIBERO suite, one row per method."""

from __future__ import annotations

from typing import Mapping, Sequence

__all__ = ["TABLE1_COLUMNS", "suite_table"]

TABLE1_COLUMNS = ("Spatial", "Object", "Goal", "Long")


def suite_table(rows: Mapping[str, Mapping[str, float]], columns: Sequence[str] = TABLE1_COLUMNS) -> str:
    """Markdown table in the layout of the paper's Table 1: one row per method,
    one SR column per suite, then the unweighted ``Average`` of those columns.

    Missing suites are shown as ``-`` and left out of the average.

    >>> print(suite_table({"JOPAT": {"Spatial": 0.9, "Object": 0.8, "Goal": 0.7, "Long": 0.6}}))
    | Method | Spatial SR | Object SR | Goal SR | Long SR | Average SR |
    |---|---:|---:|---:|---:|---:|
    | JOPAT | 90.0 | 80.0 | 70.0 | 60.0 | 75.0 |
    """
    header = "| Method | " + " | ".join(f"{c} SR" for c in columns) + " | Average SR |"
    sep = "|---|" + "---:|" * (len(columns) + 1)
    lines = [header, sep]
    for method, rates in rows.items():
        cells, present = [], []
        for c in columns:
            if c in rates and rates[c] == rates[c]:
                cells.append(f"{100 * rates[c]:.1f}")
                present.append(rates[c])
            else:
                cells.append("-")
        avg = f"{100 * sum(present) / len(present):.1f}" if present else "-"
        lines.append(f"| {method} | " + " | ".join(cells) + f" | {avg} |")
    return "\n".join(lines)
