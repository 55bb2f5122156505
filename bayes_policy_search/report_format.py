"""Cell formatting shared by the report's tables (:mod:`bayes_policy_search.report` and
:mod:`bayes_policy_search.report_regression`).

Each function turns one value of the rows into the text of a markdown table cell: a return
to one decimal (:func:`num`), a model metric to 3 significant digits (:func:`sig`), a coverage
fraction (:func:`frac`), an episode number or median of them (:func:`episode`), a reach /
stays verdict (:func:`yes`), seeds as ranges (:func:`seed_list`) and the rows' commits
(:func:`commits`); :func:`median` is None for no values. A value of None (not measured, never
reached) is the empty cell. Nothing here reads files or specs.
"""

from __future__ import annotations

import statistics
from collections.abc import Mapping, Sequence
from typing import Any

__all__ = ["commits", "episode", "frac", "median", "num", "seed_list", "sig", "yes"]


def num(v: float | int | None) -> str:
    if v is None:
        return ""
    if isinstance(v, int):
        return str(v)
    return f"{v:.1f}"


def sig(v: float | None) -> str:
    """3 significant digits: 0.00123, 1.5, 535."""
    return "" if v is None else f"{v:.3g}"


def frac(v: float | None) -> str:
    return "" if v is None else f"{v:.2f}"


def episode(v: float | None) -> str:
    """An episode number or a median of them: 3, 2.5."""
    return "" if v is None else f"{v:g}"


def yes(v: bool | None) -> str:
    return "" if v is None else ("yes" if v else "no")


def median(values: Sequence[float]) -> float | None:
    """The median, None for no values (an empty cell)."""
    return statistics.median(values) if values else None


def seed_list(seeds: Sequence[int]) -> str:
    """``[0, 1, 2, 3, 7]`` -> ``"0-3, 7"``."""
    parts: list[str] = []
    seeds = sorted(seeds)
    i = 0
    while i < len(seeds):
        j = i
        while j + 1 < len(seeds) and seeds[j + 1] == seeds[j] + 1:
            j += 1
        parts.append(str(seeds[i]) if i == j else f"{seeds[i]}-{seeds[j]}")
        i = j + 1
    return ", ".join(parts)


def commits(rows: Sequence[Mapping[str, Any]], short: bool = False) -> str:
    """The rows' commits (7 hex digits), with the number of rows from a dirty tree."""
    hashes = ", ".join(sorted({str(r.get("commit", "unknown"))[:7] for r in rows}))
    dirty = sum(bool(r.get("dirty")) for r in rows)
    if short:
        return hashes + (f" ({dirty} dirty)" if dirty else "")
    text = "commit " + hashes
    return text + (f", {dirty} of {len(rows)} from a dirty tree" if dirty else ", clean tree")
