"""Atomic writers for results: Markdown/CSV tables and figures never appear half-written."""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any, Sequence

import pandas as pd

from hcdrnn.fileio import atomic_write, write_text

__all__ = ["atomic_write", "fmt", "markdown_table", "save_figure", "write_table", "write_text"]


def fmt(value: Any) -> str:
    """Numbers in tables: 4 significant digits, scientific where small or large."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "–"
    if isinstance(value, float):
        return f"{value:.4g}" if 1e-3 <= abs(value) < 1e5 or value == 0 else f"{value:.3e}"
    return str(value)


def markdown_table(df: pd.DataFrame) -> str:
    """A GitHub Markdown table of ``df`` (index included when named)."""
    frame = df.reset_index() if df.index.name else df
    head = "| " + " | ".join(str(c) for c in frame.columns) + " |"
    rule = "|" + "|".join("---" for _ in frame.columns) + "|"
    rows = ["| " + " | ".join(fmt(v) for v in row) + " |" for row in frame.itertuples(index=False)]
    return "\n".join([head, rule, *rows])


def write_table(out_dir: str | os.PathLike, name: str, df: pd.DataFrame, title: str, notes: Sequence[str] = ()) -> str:
    """Write ``name.md`` (title, table, notes) and ``name.csv``; return the Markdown."""
    out_dir = Path(out_dir)
    text = f"## {title}\n\n{markdown_table(df)}\n"
    if notes:
        text += "\n" + "\n".join(f"- {n}" for n in notes) + "\n"
    write_text(out_dir / f"{name}.md", text)
    atomic_write(out_dir / f"{name}.csv", lambda tmp: df.to_csv(tmp, index=bool(df.index.name)))
    return text


def save_figure(fig, path: str | os.PathLike) -> Path:
    """Save a matplotlib figure atomically (PNG) and close it."""
    import matplotlib.pyplot as plt

    try:
        return atomic_write(path, lambda tmp: fig.savefig(tmp, format="png", dpi=110, bbox_inches="tight"))
    finally:
        plt.close(fig)
