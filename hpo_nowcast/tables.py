"""The one Markdown table renderer: every table the package prints or writes goes through it.

Part of the base layer, and imports nothing itself (it takes a pandas frame): training,
evaluation, the study and the CLI all render tables.
"""

from __future__ import annotations

from typing import Any


def markdown_table(
    frame: Any, digits: str = ".4f", index: bool = True, missing: str = "n/a"
) -> str:
    """``frame`` as a Markdown table: numbers formatted with ``digits`` (a format spec), a
    missing value (None or NaN) as ``missing``, two-level columns joined by a space."""
    flat = frame.copy()
    if flat.columns.nlevels > 1:
        flat.columns = [" ".join(map(str, c)) for c in flat.columns]
    shown = flat.astype(object).where(flat.notna(), None)
    return shown.to_markdown(index=index, floatfmt=digits, missingval=missing)
