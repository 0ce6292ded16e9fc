"""The report of a sweep (``python -m diverfollow.sweep --plots``): degradation curves and one static HTML page.

For each factor of the sweep (and the scenario, where there are several) one PNG,
``OUT/plots/<key>.png``, holds a panel per summary figure: the figure against the factor's
value, one line per perception mode and policy (and scenario), the median over the
episodes (and the other factors' values) at each value, with the interquartile band.
A factor drawn at random (many distinct values) is binned at its quantiles first.
``OUT/report.html`` embeds those PNGs (base64) beside the sweep's definition, its failed
cells, a table of each cell's mean figures and (folded) the episodes: one file that opens in
a browser without a server.
"""

from __future__ import annotations

import base64
import html
import io
from pathlib import Path
from typing import Any

import numpy as np

from diverfollow.io import write_atomic

#: Columns of the table that label an episode rather than measure it.
_NOT_FIGURES = frozenset(
    {"task", "perception", "policy", "scenario", "seed", "episode", "cell", "status", "error", "ending"}
)
#: A numeric factor with more distinct values than this is binned at its quantiles.
MAX_DISTINCT_VALUES = 12
QUANTILE_BINS = 8
#: The page lists at most this many episodes (the table files hold them all).
MAX_EPISODE_ROWS = 2000


def figure_columns(table: Any, factor_keys: list[str]) -> list[str]:
    """The numeric per-episode figures of ``table`` (its columns that are neither labels nor factors)."""
    import pandas as pd

    return [
        column for column in table.columns
        if column not in _NOT_FIGURES and column not in factor_keys and pd.api.types.is_numeric_dtype(table[column])
    ]  # fmt: skip


def _x_positions(values: Any) -> tuple[Any, list[float], list[str] | None]:
    """Each row's x group, the groups' x positions and, for names, their tick labels."""
    import pandas as pd

    if not pd.api.types.is_numeric_dtype(values):
        names = list(dict.fromkeys(values.astype(str)))
        return values.astype(str), list(range(len(names))), names
    numbers = values.astype(float)
    if numbers.nunique() <= MAX_DISTINCT_VALUES:
        return numbers, sorted(numbers.unique()), None
    bins = pd.qcut(numbers, QUANTILE_BINS, duplicates="drop")
    centres = numbers.groupby(bins, observed=True).median()
    groups = bins.map(dict(centres.items())).astype(float)
    return groups, sorted(centres), None


def plot_factor(table: Any, factor: str, figures: list[str], path: Path) -> None:
    """One PNG: every figure against ``factor``, a line per perception/policy(/scenario), median and IQR band."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ok = table[table["status"] == "ok"]
    line_keys = ["perception", "policy"] + (["scenario"] if table["scenario"].nunique() > 1 and factor != "scenario"
                                            else [])  # fmt: skip
    groups, positions, tick_labels = _x_positions(ok[factor])
    columns = 3
    rows = int(np.ceil(len(figures) / columns))
    fig, axes = plt.subplots(rows, columns, figsize=(4.2 * columns, 3.0 * rows), squeeze=False)
    for ax, figure in zip(axes.flat, figures, strict=False):
        for label, lines in ok.groupby(line_keys, sort=False):
            values = lines[figure].astype(float)
            by_x = values.groupby(groups.loc[lines.index]).quantile([0.25, 0.5, 0.75]).unstack()
            if by_x.empty:
                continue
            if tick_labels:  # names: at their place in the sweep's order
                by_x = by_x.set_axis([tick_labels.index(v) for v in by_x.index]).sort_index()
            x = list(by_x.index)
            name = "/".join(label) if isinstance(label, tuple) else str(label)
            (line,) = ax.plot(x, by_x[0.5], marker="o", label=name)
            ax.fill_between(x, by_x[0.25], by_x[0.75], color=line.get_color(), alpha=0.2, linewidth=0)
        ax.set_title(figure, fontsize=9)
        ax.set_xlabel(factor, fontsize=8)
        ax.tick_params(labelsize=7)
        if tick_labels:
            ax.set_xticks(positions, tick_labels)
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[len(figures):]:
        ax.axis("off")
    handles, labels = axes.flat[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="upper center", ncol=min(4, max(1, len(labels))), fontsize=8)
    fig.suptitle(f"median and interquartile range over episodes (and the other factors) vs {factor}", fontsize=9,
                 y=0.995 - 0.35 / (3.0 * rows))  # fmt: skip
    fig.tight_layout(rect=(0, 0, 1, 1 - 0.6 / (3.0 * rows)))
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=90)
    plt.close(fig)
    write_atomic(path, buffer.getvalue())


def cell_summary(table: Any, factor_keys: list[str]) -> Any:
    """One row per cell: its labels, the episodes, collisions and lost episodes, and each figure's mean."""
    keys = [*factor_keys, "task", "perception", "policy", "scenario"]
    figures = figure_columns(table, factor_keys)
    ok = table[table["status"] == "ok"]
    grouped = ok.groupby(keys, sort=False, dropna=False)
    summary = grouped[figures].mean()
    summary.insert(0, "episodes", grouped.size())
    summary.insert(1, "collisions", grouped["ending"].apply(lambda e: int(e.str.startswith("collision").sum())))
    summary.insert(2, "lost", grouped["ending"].apply(lambda e: int((e == "lost").sum())))
    return summary.reset_index()


_STYLE = """body{font-family:sans-serif;margin:1.5em;color:#222}table{border-collapse:collapse;font-size:12px}
td,th{border:1px solid #ccc;padding:2px 6px;text-align:right}th{background:#eee}code{background:#f4f4f4}
.scroll{overflow-x:auto}img{max-width:100%;border:1px solid #ddd;margin:0.5em 0}"""


def write_report(folder: Path, table: Any, manifest: dict[str, Any]) -> Path:
    """Write the plots (``folder/plots``) and ``folder/report.html``; return the HTML file's path."""
    definition = manifest["definition"]
    factor_keys = [*definition["grid"], *definition["random"]]
    figures = figure_columns(table, factor_keys)
    axes = factor_keys + (["scenario"] if len(definition["scenario"]) > 1 else [])
    images = []
    ok = table[table["status"] == "ok"]
    for factor in axes:
        if ok.empty or not figures:
            break
        path = folder / "plots" / f"{factor}.png"
        plot_factor(table, factor, figures, path)
        images.append((factor, base64.b64encode(path.read_bytes()).decode("ascii")))
    cells = manifest["cells"]
    parts = [
        "<!DOCTYPE html><html><head><meta charset='utf-8'><title>diverfollow sweep</title>",
        f"<style>{_STYLE}</style></head><body><h1>diverfollow sweep</h1>",
        f"<p>Command: <code>{html.escape(manifest['command'])}</code></p>",
        f"<p>{cells['ok']} of {cells['total']} cells done, {len(cells['failed'])} failed, {cells['missing']} "
        f"missing; {int((table['status'] == 'ok').sum())} episodes in the table "
        f"(<code>{html.escape(manifest['table']['csv'])}</code>, <code>{html.escape(manifest['table']['parquet'])}"
        "</code>).</p><h2>Definition</h2><table>",
        *(f"<tr><th>{html.escape(key)}</th><td style='text-align:left'>{html.escape(str(value))}</td></tr>"
          for key, value in definition.items()),
        "</table>",
    ]  # fmt: skip
    if cells["failed"]:
        import pandas as pd

        parts += ["<h2>Failed cells</h2>", pd.DataFrame(cells["failed"]).to_html(index=False)]
    parts += [f"<h2>Figures against {html.escape(factor)}</h2><img alt='{html.escape(factor)}' "
              f"src='data:image/png;base64,{data}'>" for factor, data in images]  # fmt: skip
    if not ok.empty:
        summary = cell_summary(table, factor_keys)
        parts += ["<h2>Cells (mean of each figure over the episodes)</h2><div class='scroll'>",
                  summary.to_html(index=False, float_format=lambda v: f"{v:.4g}", na_rep=""), "</div>"]  # fmt: skip
    shown = table.head(MAX_EPISODE_ROWS)
    parts += [f"<h2>Episodes</h2><details><summary>{len(shown)} of {len(table)} rows (all in the CSV and Parquet "
              "files)</summary><div class='scroll'>",
              shown.to_html(index=False, float_format=lambda v: f"{v:.4g}", na_rep=""), "</div></details>"]  # fmt: skip
    parts.append("</body></html>\n")
    path = folder / "report.html"
    write_atomic(path, "\n".join(parts).encode())
    return path
