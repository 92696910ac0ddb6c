"""Plain-text tables for the command line (one formatter for every report)."""
from __future__ import annotations

from typing import Sequence


def format_table(headers: Sequence[str], rows: Sequence[Sequence[object]],
                 footer: Sequence[object] | None = None) -> str:
    """Columns aligned (numbers right, text left), a rule under the header and above the footer."""
    cells = [[_cell(v) for v in r] for r in rows]
    foot = [_cell(v) for v in footer] if footer is not None else None
    every = [list(headers)] + cells + ([foot] if foot else [])
    widths = [max(len(r[i]) for r in every) for i in range(len(headers))]
    numeric = [all(_is_number(r[i]) for r in cells + ([foot] if foot else []) if r[i]) for i in range(len(headers))]

    def line(r: Sequence[str]) -> str:
        return "  ".join(v.rjust(w) if num else v.ljust(w) for v, w, num in zip(r, widths, numeric)).rstrip()

    rule = "  ".join("-" * w for w in widths)
    out = [line(headers), rule] + [line(r) for r in cells]
    if foot:
        out += [rule, line(foot)]
    return "\n".join(out)


def _cell(v: object) -> str:
    if isinstance(v, float):
        return f"{v:.1f}"
    return str(v)


def _is_number(s: str) -> bool:
    try:
        float(s)
    except ValueError:
        return False
    return True
