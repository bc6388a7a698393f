"""The sweep's results: one row per cell × method, and their summaries.

`OUT/results.csv` (one row per cell × method), `OUT/results.md` (mean ± std of ATE per
method and configuration, per world) and `OUT/results.png` (grouped bars of the same),
each written whole or not at all.
"""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from linslam.formats import atomic_write
from sim.harness.ablation.grid import Cell, cell_dir, format_fraction, on_off

TIMING_COLUMN_PREFIXES: tuple[str, ...] = ("timing_s", "realtime_factor", "cell_seconds")

_KEY_COLUMNS = (
    "world", "route", "seed_index", "seed", "gps", "outliers", "false_loops", "refine",
)  # fmt: skip

# The ATE figures summarised in results.md, when the cells have them (see sim.harness.evaluation).
ATE_METRICS: dict[str, str] = {
    "ate_m": "after the best rigid alignment to ground truth",
    "ate_enu_m": "each method's output as it is, in the ENU frame (GPS on)",
    "ate_georeferenced_m": "after a rigid fit of the keyframes to their GPS fixes (GPS on)",
}


def collect_results(out_dir: str | Path, cells: Iterable[Cell]) -> list[dict[str, Any]]:
    """One row per cell × method, from the cells' metrics.json; one row per failed cell.

    Per-method metrics (a dict keyed by the methods of `ate_m`) give that method's value;
    everything else is the cell's and repeats on each of its rows. Nested dicts are
    flattened with dots (`loops.verified`, `rpe.trans_m`). A cell neither done nor failed
    (not run yet) has no row.
    """
    out_dir = Path(out_dir)
    rows: list[dict[str, Any]] = []
    for cell in cells:
        key = _cell_key(cell)
        folder = cell_dir(out_dir, cell)
        if (folder / "metrics.json").is_file():
            metrics = json.loads((folder / "metrics.json").read_text())
            record = json.loads((folder / "cell.json").read_text())
            rows.extend(_metric_rows(key, metrics, record.get("cell_seconds")))
            continue
        error_file = out_dir / "errors" / f"{cell.name}.json"
        if error_file.is_file():
            error = json.loads(error_file.read_text()).get("error")
            rows.append({**key, "method": "", "status": "failed", "error": error})
    return rows


def _cell_key(cell: Cell) -> dict[str, Any]:
    return {
        "world": cell.world_name,
        "route": cell.route,
        "seed_index": cell.seed_index,
        "seed": cell.seed,
        "gps": on_off(cell.gps),
        "outliers": on_off(cell.outliers),
        "false_loops": cell.false_loops,
        "refine": cell.refine,
    }


def _metric_rows(
    key: dict[str, Any], metrics: Mapping[str, Any], cell_seconds: float | None
) -> list[dict[str, Any]]:
    ate = metrics.get("ate_m")
    methods = list(ate) if isinstance(ate, Mapping) else []
    shared: dict[str, Any] = {}
    per_method: dict[str, dict[str, Any]] = {m: {} for m in methods}
    for name, value in metrics.items():
        # Per-method iff every key is a method: timing_s has an "odometry" key too (the
        # front-end's time), which is not the odometry method's.
        if isinstance(value, Mapping) and value and set(value) <= set(methods):
            for method, method_value in value.items():
                per_method[method].update(_flatten(name, method_value))
        else:
            shared.update(_flatten(name, value))
    if cell_seconds is not None:
        shared["cell_seconds"] = cell_seconds
    # The cell's own parameters win over metrics of the same name (metrics.json repeats
    # world, route and seed).
    if not methods:
        return [{**shared, **key, "method": "", "status": "ok"}]
    return [
        {**per_method[method], **shared, **key, "method": method, "status": "ok"}
        for method in methods
    ]


def _flatten(prefix: str, value: Any) -> dict[str, Any]:
    if isinstance(value, Mapping):
        flat: dict[str, Any] = {}
        for sub, sub_value in value.items():
            flat.update(_flatten(f"{prefix}.{sub}", sub_value))
        return flat
    if isinstance(value, list | tuple):
        return {prefix: json.dumps(value)}
    return {prefix: value}


def _columns(rows: Sequence[Mapping[str, Any]]) -> list[str]:
    """Key columns, method, status, ATE first; then the rest in order of appearance."""
    first = [*_KEY_COLUMNS, "method", "status", *ATE_METRICS]
    seen: dict[str, None] = {}
    for row in rows:
        for column in row:
            seen.setdefault(column, None)
    rest = [c for c in seen if c not in first and c != "error"]
    return [c for c in first if c in seen or c in ("ate_m",)] + rest + ["error"]


def write_results(
    out_dir: str | Path, rows: Sequence[Mapping[str, Any]], missing: Sequence[Cell] = ()
) -> tuple[Path, Path, Path]:
    """Write results.csv, results.md and results.png into `out_dir` (each whole or not at all).

    `missing`: cells of the grid neither done nor failed (an interrupted sweep); the results
    are then marked partial: a `missing` row per cell in results.csv, the list at the top of
    results.md, "partial" in the figure's title.
    """
    out_dir = Path(out_dir)
    csv_path, md_path, png_path = (out_dir / f"results.{ext}" for ext in ("csv", "md", "png"))
    rows = [*rows, *({**_cell_key(c), "method": "", "status": "missing"} for c in missing)]
    columns = _columns(rows)
    with atomic_write(csv_path) as handle:
        writer = csv.DictWriter(handle, fieldnames=columns, lineterminator="\n")
        writer.writeheader()
        for row in rows:
            writer.writerow({c: _csv_value(row.get(c)) for c in columns})
    with atomic_write(md_path) as handle:
        handle.write(results_markdown(rows, [cell.name for cell in missing]))
    _plot_results(rows, png_path, partial=bool(missing))
    return csv_path, md_path, png_path


def _csv_value(value: Any) -> Any:
    if value is None:
        return ""
    if isinstance(value, float):
        return repr(value)  # full precision: the CSV is data, not a report
    return value


def _configuration(row: Mapping[str, Any]) -> tuple[str, str, str, float, str]:
    refine = row.get("refine") or "linear"  # rows of sweeps from before the axis
    return (row["route"], row["gps"], row["outliers"], float(row["false_loops"]), refine)


def _summaries(
    rows: Sequence[Mapping[str, Any]], metric: str
) -> dict[str, dict[tuple, dict[str, tuple[float, float, int]]]]:
    """world -> configuration -> method -> (mean, sample std, n) of `metric` over seeds."""
    values: dict[str, dict[tuple, dict[str, list[float]]]] = {}
    for row in rows:
        value = row.get(metric)
        if row.get("status") != "ok" or value is None or value == "":
            continue
        by_config = values.setdefault(row["world"], {}).setdefault(_configuration(row), {})
        by_config.setdefault(row["method"], []).append(float(value))
    return {
        world: {
            config: {
                method: (
                    float(np.mean(v)),
                    float(np.std(v, ddof=1)) if len(v) > 1 else 0.0,
                    len(v),
                )
                for method, v in methods.items()
            }
            for config, methods in configs.items()
        }
        for world, configs in values.items()
    }


def results_markdown(rows: Sequence[Mapping[str, Any]], missing: Sequence[str] = ()) -> str:
    """Mean ± sample std (over seeds) of ATE per method and configuration, one table per world;
    marked partial, with the missing cells named, when some were not run."""
    rows = [row for row in rows if row.get("status") != "missing"]
    lines = ["# Ablation results" + (" (PARTIAL)" if missing else ""), ""]
    if missing:
        lines += [
            f"**Partial: {len(missing)} cells of the grid are missing** (the sweep was "
            "interrupted; the next `linslam ablate` with the same arguments runs them). The "
            "means below are over the cells that are done:",
            "",
            *(f"- `{name}`" for name in missing),
            "",
        ]
    lines += [
        "ATE in metres: mean ± sample standard deviation over the n seeds of each "
        "configuration (the mean alone when n = 1).",
        "",
        *(f"- `{metric}`: {meaning}" for metric, meaning in ATE_METRICS.items()),
        "",
    ]
    worlds = list(dict.fromkeys(row["world"] for row in rows))
    for metric in ATE_METRICS:
        summaries = _summaries(rows, metric)
        for world in worlds:
            if world not in summaries:
                continue
            configs = summaries[world]
            methods = list(dict.fromkeys(m for c in configs.values() for m in c))
            lines += [f"## {world}: {metric}", ""]
            header = ["route", "gps", "outliers", "false loops", "refine", "n", *methods]
            lines.append("| " + " | ".join(header) + " |")
            lines.append("|" + "|".join(["---"] * 5 + ["--:"] * (1 + len(methods))) + "|")
            for config, by_method in configs.items():
                n = max(count for _, _, count in by_method.values())
                cells = [_mean_std(*by_method[m]) if m in by_method else "—" for m in methods]
                route, gps, outliers, fraction, refine = config
                lines.append(
                    f"| {route} | {gps} | {outliers} | {format_fraction(fraction)} | {refine} "
                    f"| {n} | " + " | ".join(cells) + " |"
                )
            lines.append("")
    failed = [row for row in rows if row.get("status") == "failed"]
    if failed:
        lines += ["## Failed cells (retried by the next run)", ""]
        for row in failed:
            lines.append(
                f"- {row['world']} {row['route']} seed {row['seed_index']} gps {row['gps']} "
                f"outliers {row['outliers']} false loops {format_fraction(row['false_loops'])} "
                f"refine {row.get('refine', 'linear')}: "
                f"{row.get('error')}"
            )
        lines.append("")
    return "\n".join(lines)


def _mean_std(mean: float, std: float, n: int) -> str:
    return f"{mean:.3f} ± {std:.3f}" if n > 1 else f"{mean:.3f}"  # no spread from one seed


def _plot_results(rows: Sequence[Mapping[str, Any]], path: Path, partial: bool = False) -> None:
    """Grouped bars: ATE per method for each configuration, error bars one sample std."""
    from matplotlib.figure import Figure  # no pyplot: its global state stays the caller's

    summaries = _summaries(rows, "ate_m")
    worlds = list(summaries) or ["(no results yet)"]
    figure = Figure(figsize=(10, 3.6 * len(worlds)))
    axes = figure.subplots(len(worlds), 1, squeeze=False)
    for ax, world in zip(axes[:, 0], worlds, strict=True):
        configs = summaries.get(world, {})
        methods = list(dict.fromkeys(m for c in configs.values() for m in c))
        width = 0.8 / max(len(methods), 1)
        x = np.arange(len(configs))
        for j, method in enumerate(methods):
            stats = [configs[c].get(method, (np.nan, 0.0, 0)) for c in configs]
            ax.bar(
                x + (j - (len(methods) - 1) / 2) * width,
                [s[0] for s in stats],
                width,
                yerr=[s[1] for s in stats],
                capsize=3,
                label=method,
            )
        routes = {c[0] for c in configs}
        stages = {c[4] for c in configs}
        labels = [
            (f"{route}\n" if len(routes) > 1 else "")
            + f"gps {gps}\noutliers {outliers}\nfalse loops {format_fraction(fraction)}"
            + (f"\nrefine {refine}" if len(stages) > 1 else "")
            for route, gps, outliers, fraction, refine in configs
        ]
        ax.set_xticks(x, labels, fontsize=8)
        ax.set_ylabel("ATE [m]")
        ax.set_title(f"{world} (PARTIAL: cells missing)" if partial else world)
        means = [s[0] for c in configs.values() for s in c.values() if s[0] > 0]
        if means and max(means) / min(means) > 30:  # odometry can dwarf the back-ends
            ax.set_yscale("log")
        if methods:
            ax.legend(fontsize=8, ncol=min(len(methods), 5))
        ax.grid(axis="y", alpha=0.3)
    figure.tight_layout()
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=110)
    with atomic_write(path, "wb") as handle:
        handle.write(buffer.getvalue())
