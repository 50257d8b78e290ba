"""``torchfluid sweep``: speed against accuracy over a grid of settings.

``torchfluid sweep CONFIG --grid key=v1,v2 [--grid key2=...] --out DIR [--set k=v ...]`` runs the
full product of the grid, one :func:`~torchfluid.run.reconstruct` run per point in
``DIR/points/<name>/``, and writes into ``DIR``:

* ``sweep.csv`` and ``sweep.json`` - one row per point: the grid values, its status (``ok`` or
  ``failed`` with the error's message: a diverged point is recorded, not fatal), the run's
  ``seconds_per_frame``, ``particles``, ``depth_rmse_mean`` (Eq. 7), ``surface_rmse_mean``,
  ``surface_rmse_rel`` and a few more summary figures, and whether it is on the Pareto front.
  Both are rewritten atomically after every point, in grid order, so an interrupted sweep keeps
  what it finished;
* ``pareto.png`` - error against seconds per frame, each point labelled by its settings, the
  Pareto front (no other point is both faster and more accurate) marked and connected. The error
  is the depth RMSE (Eq. 7) where the scene has ground-truth particles, else the surface RMSE;
* TensorBoard events with the same chart (``frames/pareto``).

Grid values are parsed as YAML, like ``--set`` values (``0.05``, ``true``, ``cuda``); a grid key
overrides the same key given with ``--set``. ``--resume`` continues a sweep in the same ``DIR``:
complete points are read back (with the wall time the earlier sweep measured), the others continue
from their checkpoints; new grid values can be added to a resumed sweep. Values containing commas
(lists) cannot be swept.

``--engine ray`` runs each point as a Ray task instead, placed by Ray's scheduler on a local Ray
instance or the cluster ``--address`` names, with ``--cpus-per-run`` CPUs (and threads) and
``--gpus-per-run`` GPUs each (:mod:`torchfluid.points`). The points write their run directories
under ``DIR`` as before, which must therefore be on a file system every node shares; the tables,
the resume and the numbers are those of the local engine.
"""

from __future__ import annotations

import itertools
import logging
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from torchfluid.config import Config, load_config, parse_yaml
from torchfluid.errors import ConfigError, UserError
from torchfluid.points import (
    EngineOptions,
    Outcome,
    csv_text,
    earlier_walls,
    open_engine,
    plan_points,
    run_points,
)
from torchfluid.runtime import atomic_path, write_json, write_text

log = logging.getLogger(__name__)

#: Summary fields of a point's metrics.json copied into its sweep row.
SUMMARY_FIELDS = (
    "seconds_per_frame",
    "particles",
    "depth_rmse_mean",
    "depth_rmse_static",
    "surface_rmse_mean",
    "surface_rmse_rel",
    "heightfield_rmse_mean",
    "spacing",
    "depth",
    "steps_per_frame",
    "dt",
    "rollbacks",
    "frames",
    "device",
)

#: Error metrics in order of preference, with the chart's axis label.
ERROR_METRICS = {
    "depth_rmse_mean": "depth RMSE, Eq. 7",
    "surface_rmse_mean": "surface RMSE",
}

#: Horizontal reference lines of the chart per error metric: (summary field, legend), averaged
#: over the finished points.
REFERENCE_LINES = {
    "depth_rmse_mean": (
        ("depth_rmse_static", "the fluid left at rest (Eq. 7 without guidance), mean"),
    ),
    "surface_rmse_mean": (
        ("heightfield_rmse_mean", "height-field stage alone (the targets' own error), mean"),
    ),
}

#: The chart shows errors in millimetres (the tables keep metres).
CHART_ERROR_SCALE = 1e3

OK = "ok"
FAILED = "failed"


# --------------------------------------------------------------------------- the grid


@dataclass(frozen=True)
class GridAxis:
    """One ``--grid key=v1,v2`` argument.

    Attributes:
        key: the dotted config key.
        texts: the values as given (what goes into the config override and the point's name).
        values: the values parsed as YAML (what the tables hold).
    """

    key: str
    texts: tuple[str, ...]
    values: tuple[Any, ...]


def parse_grid_axis(spec: str) -> GridAxis:
    """Parse ``key=v1,v2,...`` (values parsed as YAML).

    Raises:
        UserError: no ``=``, an empty key, or an empty value.

    >>> parse_grid_axis("fluid.spacing=0.05,0.04").values
    (0.05, 0.04)
    """
    key, sep, rest = spec.partition("=")
    key = key.strip()
    if not sep or not key or not re.fullmatch(r"[A-Za-z_][\w.]*", key):
        raise UserError(f"--grid expects key=v1,v2,..., got {spec!r}")
    texts = tuple(t.strip() for t in rest.split(","))
    if not texts or any(not t for t in texts):
        raise UserError(f"--grid {spec!r}: every value must be non-empty (key=v1,v2,...)")
    try:
        values = tuple(parse_yaml(t) for t in texts)
    except (yaml.YAMLError, ValueError) as exc:
        raise UserError(f"--grid {spec!r}: a value is not valid YAML") from exc
    return GridAxis(key, texts, values)


def parse_grid(specs: Sequence[str]) -> list[GridAxis]:
    """Parse every ``--grid`` argument; a key given twice is an error.

    Raises:
        UserError: no axis, bad syntax, or a repeated key.
    """
    if not specs:
        raise UserError("sweep needs at least one --grid key=v1,v2,...")
    axes = [parse_grid_axis(s) for s in specs]
    keys = [a.key for a in axes]
    repeated = sorted({k for k in keys if keys.count(k) > 1})
    if repeated:
        raise UserError(f"--grid key {repeated[0]!r} is given more than once")
    return axes


def grid_points(axes: Sequence[GridAxis]) -> list[dict[str, int]]:
    """The product of the axes as ``{key: index into the axis' values}``, first axis slowest.

    >>> grid_points([GridAxis("a", ("1", "2"), (1, 2)), GridAxis("b", ("x",), ("x",))])
    [{'a': 0, 'b': 0}, {'a': 1, 'b': 0}]
    """
    keys = [a.key for a in axes]
    combos = itertools.product(*(range(len(a.values)) for a in axes))
    return [dict(zip(keys, combo, strict=True)) for combo in combos]


def point_overrides(axes: Sequence[GridAxis], point: dict[str, int]) -> list[str]:
    """The ``key=value`` overrides of one grid point."""
    return [f"{a.key}={a.texts[point[a.key]]}" for a in axes]


def point_settings(axes: Sequence[GridAxis], point: dict[str, int]) -> dict[str, Any]:
    """The parsed grid values of one point, ``{key: value}``."""
    return {a.key: a.values[point[a.key]] for a in axes}


def point_name(index: int, axes: Sequence[GridAxis], point: dict[str, int]) -> str:
    """A directory name for the point: its index and settings, file-name safe.

    >>> point_name(3, [GridAxis("fluid.spacing", ("0.05",), (0.05,))], {"fluid.spacing": 0})
    '003_fluid.spacing=0.05'
    """
    parts = [f"{a.key}={a.texts[point[a.key]]}" for a in axes]
    text = re.sub(r"[^A-Za-z0-9._=+-]+", "-", "_".join(parts))
    return f"{index:03d}_{text}"[:150]


def short_keys(keys: Sequence[str]) -> dict[str, str]:
    """The last component of each dotted key, or the whole key where that is ambiguous.

    >>> short_keys(["fluid.spacing", "guidance.dt", "sph.dt"])
    {'fluid.spacing': 'spacing', 'guidance.dt': 'guidance.dt', 'sph.dt': 'sph.dt'}
    """
    last = [k.rsplit(".", 1)[-1] for k in keys]
    return {k: s if last.count(s) == 1 else k for k, s in zip(keys, last, strict=True)}


def point_label(axes: Sequence[GridAxis], point: dict[str, int]) -> str:
    """The chart label of a point, e.g. ``spacing=0.05 dt=0.002``."""
    names = short_keys([a.key for a in axes])
    return " ".join(f"{names[a.key]}={a.texts[point[a.key]]}" for a in axes)


def load_point_configs(
    config: str | Path, overrides: Sequence[str], axes: Sequence[GridAxis]
) -> list[Config]:
    """Every point's config, loaded before anything runs (a bad key or value fails fast).

    Raises:
        UserError: naming the grid value whose config cannot be loaded (unknown key, wrong type,
            value out of range).
    """
    configs = []
    for point in grid_points(axes):
        extra = point_overrides(axes, point)
        try:
            configs.append(load_config(config, [*overrides, *extra]))
        except ConfigError as exc:
            raise ConfigError(f"sweep point {' '.join(extra)}: {exc}") from exc
    return configs


# --------------------------------------------------------------------------- Pareto front


def _finite(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def pareto_front(times: Sequence[float | None], errors: Sequence[float | None]) -> list[int]:
    """Indices of the non-dominated points, fastest first.

    A point is dominated when another one is no slower and no less accurate, and strictly better
    in one of the two. Points with a missing or non-finite time or error are never on the front;
    identical points are both on it.

    Args:
        times: seconds per frame of each point (lower is better).
        errors: error of each point (lower is better).

    Returns:
        The front's indices sorted by time (then error).

    >>> pareto_front([1.0, 2.0, 3.0, 2.5], [3.0, 1.0, 0.5, 2.0])
    [0, 1, 2]
    """
    if len(times) != len(errors):
        raise ValueError(f"times and errors differ in length: {len(times)} != {len(errors)}")
    valid = [i for i in range(len(times)) if _finite(times[i]) and _finite(errors[i])]

    def dominates(j: int, i: int) -> bool:
        tj, ej, ti, ei = times[j], errors[j], times[i], errors[i]
        return tj <= ti and ej <= ei and (tj < ti or ej < ei)

    front = [i for i in valid if not any(dominates(j, i) for j in valid)]
    return sorted(front, key=lambda i: (times[i], errors[i], i))


def error_metric(records: Sequence[dict[str, Any]]) -> str | None:
    """The error the chart shows: depth RMSE where any finished point has it, else surface RMSE,
    else None (an input without ground truth)."""
    for metric in ERROR_METRICS:
        if any(r["status"] == OK and _finite(r.get(metric)) for r in records):
            return metric
    return None


def mark_front(records: list[dict[str, Any]], metric: str | None) -> list[int]:
    """Set each record's ``pareto`` flag; returns the front's indices (fastest first)."""
    if metric is None:
        front: list[int] = []
    else:
        done = [r if r["status"] == OK else {} for r in records]
        times = [r.get("seconds_per_frame") for r in done]
        errors = [r.get(metric) for r in done]
        front = pareto_front(times, errors)
    for i, r in enumerate(records):
        r["pareto"] = i in front
    return front


# --------------------------------------------------------------------------- one point


def point_record(
    name: str,
    settings: dict[str, Any],
    label: str,
    summary: dict[str, Any] | None,
    message: str = "",
    wall_seconds: float | None = None,
) -> dict[str, Any]:
    """One row of the sweep's tables: the settings, status and the summary figures."""
    summary = summary or {}
    return {
        "point": name,
        "label": label,
        **settings,
        "status": OK if not message else FAILED,
        **{k: summary.get(k) for k in SUMMARY_FIELDS},
        "wall_seconds": wall_seconds,
        "pareto": False,
        "message": message,
    }


# --------------------------------------------------------------------------- outputs


def table_columns(axes: Sequence[GridAxis]) -> list[str]:
    """Columns of sweep.csv: the point, its grid values, status, figures, front flag, message."""
    return [
        "point", *(a.key for a in axes), "status", *SUMMARY_FIELDS, "wall_seconds", "pareto",
        "message",
    ]


def write_tables(
    out: Path,
    config: str | Path,
    overrides: Sequence[str],
    axes: Sequence[GridAxis],
    records: list[dict[str, Any]],
) -> dict[str, Any]:
    """Mark the front and write sweep.csv and sweep.json (atomically); returns the JSON data."""
    metric = error_metric(records)
    front = mark_front(records, metric)
    data = {
        "config": str(config),
        "overrides": list(overrides),
        "grid": {a.key: list(a.values) for a in axes},
        "error_metric": metric,
        "error_label": f"{ERROR_METRICS[metric]} (m)" if metric else None,
        "pareto": [records[i]["point"] for i in front],
        "points": records,
    }
    write_text(out / "sweep.csv", csv_text(records, table_columns(axes)))
    write_json(out / "sweep.json", data)
    return data


def _log_scale(values: Sequence[float]) -> bool:
    return len(values) > 1 and min(values) > 0 and max(values) / min(values) > 8.0


def _plain_log_axis(axis, set_scale) -> None:
    """A log axis with plain tick labels at 1, 2 and 5 per decade."""
    from matplotlib.ticker import FormatStrFormatter, LogLocator, NullFormatter

    set_scale("log")
    axis.set_major_locator(LogLocator(subs=(1.0, 2.0, 5.0)))
    axis.set_major_formatter(FormatStrFormatter("%g"))
    axis.set_minor_formatter(NullFormatter())


def pareto_figure(records: Sequence[dict[str, Any]], metric: str | None, title: str):
    """Error against seconds per frame: every finished point labelled, the front marked and
    connected, failed points listed underneath."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(8.0, 5.5), layout="constrained")
    ax = fig.add_subplot()
    ok = [r for r in records if r["status"] == OK and metric and _finite(r.get(metric))
          and _finite(r.get("seconds_per_frame"))]

    def xy(rows: Sequence[dict[str, Any]]) -> tuple[list[float], list[float]]:
        return ([r["seconds_per_frame"] for r in rows],
                [CHART_ERROR_SCALE * r[metric] for r in rows])

    front = sorted((r for r in ok if r["pareto"]), key=lambda r: r["seconds_per_frame"])
    others = [r for r in ok if not r["pareto"]]
    if others:
        ax.scatter(*xy(others), s=36, color="0.55", label="dominated", zorder=2)
    if front:
        ax.plot(*xy(front), "-o", color="tab:red", markersize=8, linewidth=1.5,
                label="Pareto front", zorder=3)
    by_time = sorted(ok, key=lambda r: r["seconds_per_frame"])
    for k, (r, x, y) in enumerate(zip(by_time, *xy(by_time), strict=True)):
        text = r["label"] + (f"\n{r['particles']} particles" if r.get("particles") else "")
        above = k % 2 == 0
        ax.annotate(text, (x, y), textcoords="offset points", xytext=(7, 6 if above else -8),
                    va="bottom" if above else "top", fontsize=7.5)
    for key, label in REFERENCE_LINES.get(metric or "", ()):
        values = [r[key] for r in ok if _finite(r.get(key))]
        if values:
            ax.axhline(CHART_ERROR_SCALE * sum(values) / len(values), color="tab:blue",
                       linestyle=":", label=label)
    ax.margins(x=0.15, y=0.1)
    if _log_scale([r["seconds_per_frame"] for r in ok]):
        _plain_log_axis(ax.xaxis, ax.set_xscale)
    if _log_scale(xy(ok)[1]):
        _plain_log_axis(ax.yaxis, ax.set_yscale)
    ax.set_xlabel("seconds per frame (height field + guided SPH)")
    ax.set_ylabel(f"{ERROR_METRICS[metric]} (mm)" if metric else "error (no ground truth)")
    ax.set_title(title, fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    if ok:
        ax.legend(fontsize=8, loc="best")
    else:
        ax.text(0.5, 0.5, "no finished point with an error to chart", ha="center",
                transform=ax.transAxes)
    failed = [r for r in records if r["status"] != OK]
    if failed:
        lines = [f"failed: {r['label']}: {r['message'].split(';')[0][:110]}" for r in failed[:6]]
        if len(failed) > 6:
            lines.append(f"... and {len(failed) - 6} more failed points")
        fig.text(0.01, 0.005, "\n".join(lines), fontsize=6.5, color="tab:red", va="bottom")
        fig.get_layout_engine().set(rect=(0, 0.03 * len(lines), 1, 1 - 0.03 * len(lines)))
    return fig


def chart_title(config: str | Path, records: Sequence[dict[str, Any]]) -> str:
    """``<config> (<frames> frames, on <device>)`` from the finished points."""
    done = [r for r in records if r["status"] == OK]
    frames = sorted({r["frames"] for r in done if r.get("frames") is not None})
    devices = sorted({str(r["device"]) for r in done if r.get("device")})
    details = []
    if frames:
        details.append(f"{'/'.join(map(str, frames))} frames")
    if devices:
        details.append("on " + "/".join(devices))
    return Path(config).stem + (f" ({', '.join(details)})" if details else "")


def write_chart(out: Path, config: str | Path, records: Sequence[dict[str, Any]],
                metric: str | None) -> Path:
    """pareto.png (atomically) and the same figure in TensorBoard (``frames/pareto``)."""
    from torchfluid.logging import RunLogger

    fig = pareto_figure(records, metric, chart_title(config, records))
    path = out / "pareto.png"
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=130)
    logger = RunLogger(out)
    try:
        logger.figure("pareto", fig)
    finally:
        logger.close()
    return path


# --------------------------------------------------------------------------- the sweep


@dataclass(frozen=True)
class SweepResult:
    """What :func:`run_sweep` wrote.

    Attributes:
        out: the sweep directory.
        records: one row per point (as in sweep.json).
        front: names of the points on the Pareto front, fastest first.
        error_metric: the summary field charted as the error (None without ground truth).
    """

    out: Path
    records: list[dict[str, Any]]
    front: list[str]
    error_metric: str | None


def run_sweep(
    config: str | Path,
    grid: Sequence[str],
    out: str | Path,
    overrides: Sequence[str] = (),
    device: str | None = None,
    resume: bool = False,
    progress: bool = True,
    engine: EngineOptions | None = None,
) -> SweepResult:
    """Run every point of the grid and write the tables and the chart into ``out``.

    Args:
        config: the YAML config file every point starts from.
        grid: ``key=v1,v2,...`` strings (the product is swept).
        out: the sweep directory (points go to ``out/points/<name>/``).
        overrides: ``key=value`` strings applied to every point (before the grid's).
        device: ``auto | cpu | cuda`` for every point (unless ``device`` is a grid key).
        resume: continue a sweep in ``out``: finished points are read back, others continue.
        progress: show a progress bar over the points.
        engine: where the points run (default: here, one after another;
            :class:`~torchfluid.points.EngineOptions`).

    Raises:
        UserError: bad grid syntax, an unknown key or bad value, ``out`` holding an earlier sweep
            (without ``resume``), Ray asked for and missing, or every point failing.
    """
    out = Path(out)
    axes = parse_grid(grid)
    base = [*overrides, *([f"device={device}"] if device else [])]
    configs = load_point_configs(config, base, axes)
    points = grid_points(axes)
    names = [point_name(i, axes, p) for i, p in enumerate(points)]
    labels = [point_label(axes, p) for p in points]
    tasks = plan_points(out, "points", names, configs, resume, "sweep point")
    earlier = earlier_walls(out / "sweep.json", "points", "point") if resume else {}
    records: list[dict[str, Any] | None] = [None] * len(points)

    def record(i: int, outcome: Outcome) -> None:
        records[i] = point_record(names[i], point_settings(axes, points[i]), labels[i],
                                  outcome.summary, outcome.message, outcome.wall_seconds)
        write_tables(out, config, base, axes, [r for r in records if r is not None])

    with open_engine(engine or EngineOptions()) as runner:
        out.mkdir(parents=True, exist_ok=True)
        run_points(tasks, runner, record, resume=resume, earlier=earlier, labels=labels,
                   what=f"sweep {Path(config).stem}", progress=progress)
    done = [r for r in records if r is not None]
    data = write_tables(out, config, base, axes, done)
    write_chart(out, config, done, data["error_metric"])
    if not any(r["status"] == OK for r in done):
        raise UserError(f"every sweep point failed; the first: {done[0]['message']}")
    return SweepResult(out, done, data["pareto"], data["error_metric"])
