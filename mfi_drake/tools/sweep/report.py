"""A sweep's tables and plots: ``sweep.csv``, ``summary.csv``, ``plots/*.png|svg``.

``sweep.csv`` has one row per run: its id, swept fields, controller, seed, status, error,
``resumed``, wall time and every scalar metric of run.json (nested dicts flattened with dots;
an empty cell: no value). ``summary.csv`` has one row per grid point and controller: ``n``,
``completed`` and each metric's mean, sample standard deviation, min and max over the completed
runs. The plots show each chosen metric's mean over seeds (+-1 std) against each swept field,
one line per controller and value of the other fields (log x when positive and spanning 10x).
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

DEFAULT_PLOT_METRICS = ("peak_contact_force", "steady_state_force_error",
                        "free_space_rms_error")
STATS = ("mean", "std", "min", "max")
#: Units of the metrics of mfi_drake/metrics.py that a plot axis names most often.
METRIC_UNITS = {"peak_contact_force": "N", "steady_state_force_error": "N",
                "force_overshoot": "N", "second_contact_peak_force": "N",
                "free_space_rms_error": "m", "free_space_rms_reference_error": "m",
                "first_contact_time": "s", "settling_time": "s", "time_out_of_contact": "s",
                "impact_speed": "m/s"}


def scalar_metrics(metrics: dict, prefix: str = "") -> dict:
    """Flattens nested dicts with dotted keys and keeps the scalars (numbers, bools, None)."""
    flat = {}
    for key, value in (metrics or {}).items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            flat.update(scalar_metrics(value, f"{name}."))
        elif value is None or isinstance(value, bool | int | float):
            flat[name] = value
    return flat


def _number(value) -> float | None:
    if isinstance(value, bool):
        return float(value)
    if isinstance(value, int | float) and math.isfinite(value):
        return float(value)
    return None


def _cell(value) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return repr(value) if math.isfinite(value) else ""
    if isinstance(value, list | dict):
        import json

        return json.dumps(value)
    return str(value)


def sweep_rows(points: list[dict], summaries: list[dict]) -> tuple[list[str], list[dict]]:
    """The columns and rows of sweep.csv."""
    fields = list(points[0]["values"]) if points else []
    metric_names: list[str] = []
    rows = []
    for point, summary in zip(points, summaries, strict=True):
        metrics = scalar_metrics(summary.get("metrics"))
        for name in metrics:
            if name not in metric_names:
                metric_names.append(name)
        row = {"id": point["id"], **point["values"], "controller": point["controller"],
               "seed": point["seed"], "status": summary["status"],
               "error": summary.get("error") or "", "resumed": bool(summary.get("resumed")),
               "wall_time": summary.get("wall_time"), **metrics}
        rows.append(row)
    columns = ["id", *fields, "controller", "seed", "status", "error", "resumed", "wall_time",
               *metric_names]
    return columns, rows


def _groups(points: list[dict], rows: list[dict]) -> dict[tuple, list[dict]]:
    groups: dict[tuple, list[dict]] = {}
    for point, row in zip(points, rows, strict=True):
        key = (tuple(_cell(v) for v in point["values"].values()), point["controller"])
        groups.setdefault(key, []).append(row)
    return groups


def _stats(values: list[float]) -> dict:
    if not values:
        return dict.fromkeys(STATS)
    array = np.asarray(values, float)
    return {"mean": float(array.mean()),
            "std": float(array.std(ddof=1)) if array.size > 1 else None,
            "min": float(array.min()), "max": float(array.max())}


def summary_rows(points: list[dict], rows: list[dict], metric_names: list[str]
                 ) -> tuple[list[str], list[dict]]:
    """The columns and rows of summary.csv."""
    fields = list(points[0]["values"]) if points else []
    out = []
    for (values, controller), members in _groups(points, rows).items():
        done = [r for r in members if r["status"] == "completed"]
        row = {**dict(zip(fields, values, strict=True)), "controller": controller,
               "n": len(members), "completed": len(done)}
        for name in metric_names:
            numbers = [x for x in (_number(r.get(name)) for r in done) if x is not None]
            for stat, value in _stats(numbers).items():
                row[f"{name}_{stat}"] = value
        out.append(row)
    columns = [*fields, "controller", "n", "completed",
               *(f"{name}_{stat}" for name in metric_names for stat in STATS)]
    return columns, out


def write_csv(path: Path, columns: list[str], rows: list[dict]) -> None:
    with open(path, "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(columns)
        for row in rows:
            writer.writerow([_cell(row.get(c)) for c in columns])


def write_tables(out: Path, points: list[dict], summaries: list[dict]) -> dict:
    """Writes sweep.csv and summary.csv; returns what the plots need."""
    columns, rows = sweep_rows(points, summaries)
    write_csv(out / "sweep.csv", columns, rows)
    fields = list(points[0]["values"]) if points else []
    metric_names = columns[len(fields) + 7:]
    summary_columns, summary = summary_rows(points, rows, metric_names)
    write_csv(out / "summary.csv", summary_columns, summary)
    return {"fields": fields, "metrics": metric_names, "rows": rows, "summary": summary}


def _numeric(values: list) -> bool:
    return all(_number(v) is not None for v in values)


def plot_metric(out_dir: Path, points: list[dict], rows: list[dict], field: str, metric: str
                ) -> list[Path]:
    """``metric`` against ``field``: mean over seeds with +-1 std error bars (PNG and SVG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x_values = []
    for point in points:
        if point["values"][field] not in x_values:
            x_values.append(point["values"][field])
    numeric = _numeric(x_values)
    positions = {_cell(v): (float(v) if numeric else i) for i, v in enumerate(x_values)}
    lines: dict[str, dict] = {}
    for point, row in zip(points, rows, strict=True):
        others = [f"{k}={_cell(v)}" for k, v in point["values"].items() if k != field]
        label = ", ".join([point["controller"], *others])
        by_x = lines.setdefault(label, {})
        value = _number(row.get(metric)) if row["status"] == "completed" else None
        by_x.setdefault(_cell(point["values"][field]), [])
        if value is not None:
            by_x[_cell(point["values"][field])].append(value)
    figure, axes = plt.subplots(figsize=(6.4, 4.2))
    plotted = False
    for label, by_x in lines.items():
        xs, means, stds = [], [], []
        for key, values in by_x.items():
            if values:
                stats = _stats(values)
                xs.append(positions[key])
                means.append(stats["mean"])
                stds.append(stats["std"] or 0.0)
        if xs:
            order = np.argsort(xs)
            axes.errorbar(np.asarray(xs)[order], np.asarray(means)[order],
                          yerr=np.asarray(stds)[order], marker="o", capsize=4, label=label)
            plotted = True
    if not plotted:
        plt.close(figure)
        return []
    if numeric and min(positions.values()) > 0 \
            and max(positions.values()) / min(positions.values()) >= 10:
        axes.set_xscale("log")
    if not numeric:
        axes.set_xticks(list(positions.values()), list(positions))
    seeds = len({p["seed"] for p in points})
    axes.set_xlabel(field)
    axes.set_ylabel(f"{metric} ({METRIC_UNITS[metric]})" if metric in METRIC_UNITS else metric)
    axes.set_title(f"{metric} vs {field.split('.')[-1]} (mean ± 1 std over {seeds} seed"
                   f"{'s' if seeds != 1 else ''})", fontsize=10)
    axes.grid(True, alpha=0.3)
    axes.legend(fontsize=8)
    figure.tight_layout()
    out_dir.mkdir(parents=True, exist_ok=True)
    stem = f"{metric}_vs_{field}".replace("/", "_")
    paths = [out_dir / f"{stem}.png", out_dir / f"{stem}.svg"]
    for path in paths:
        figure.savefig(path, dpi=120)
    plt.close(figure)
    return paths


def write_plots(out: Path, points: list[dict], tables: dict, metrics: list[str]
                ) -> tuple[list[Path], list[str]]:
    """Every chosen metric against every swept field; returns the files and the metrics that
    no completed run has (not plotted)."""
    paths, missing = [], []
    for metric in metrics:
        if metric not in tables["metrics"]:
            missing.append(metric)
            continue
        for field in tables["fields"]:
            paths += plot_metric(out / "plots", points, tables["rows"], field, metric)
    return paths, missing
