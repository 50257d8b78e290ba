#!/usr/bin/env python
"""Tables of ``scripts/testset/score.py`` results: per video, the means over the oblique seas, the
worst case, and the photometric residual beside the true error.

    python scripts/testset/table.py OUT/manifest.json NAME=SCORES.json [NAME=SCORES.json ...]

Each ``NAME=SCORES.json`` is one ``score.py --json`` file (several files of one setting, for
instance a run split over videos, are joined with ``+``: ``after=a.json+b.json``). Figures are
RMSE over the truth's standard deviation (``heightfield_rel``, the low-frequency field; ``fluid``,
the fluid surface); ``light err`` is the angle between the estimated and the true light
direction, in degrees, where ``light: auto`` estimated it.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path


def load(spec: str) -> dict[tuple[str, str], dict]:
    rows = {}
    for path in spec.split("+"):
        for row in json.loads(Path(path).read_text())["rows"]:
            rows[row["video"], row["stage"]] = row
    return rows


def true_light(entry: dict) -> tuple[float, float]:
    values = dict(s.split("=") for s in entry["set"])
    return float(values["light.tilt_deg"]), float(values["light.slant_deg"])


def direction(tilt: float, slant: float) -> tuple[float, float, float]:
    t, s = math.radians(tilt), math.radians(slant)
    return math.sin(s) * math.cos(t), math.sin(s) * math.sin(t), math.cos(s)


def light_error(row: dict, entry: dict) -> float | None:
    light = row.get("light")
    if not light or light.get("tilt") == "given" and light.get("slant") == "given":
        return None
    a, b = direction(light["tilt_deg"], light["slant_deg"]), direction(*true_light(entry))
    cosine = max(-1.0, min(1.0, sum(x * y for x, y in zip(a, b, strict=True))))
    return math.degrees(math.acos(cosine))


def cell(value: float | None, digits: int = 2) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def mean(values: list[float | None]) -> float | None:
    kept = [v for v in values if v is not None]
    return sum(kept) / len(kept) if kept else None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("manifest", type=Path)
    parser.add_argument("settings", nargs="+", help="NAME=SCORES.json[+SCORES.json...]")
    args = parser.parse_args()
    manifest = json.loads(args.manifest.read_text())
    settings = {spec.split("=", 1)[0]: load(spec.split("=", 1)[1]) for spec in args.settings}
    columns = []  # (setting, stage, figure)
    for name, rows in settings.items():
        order = ["pentland", "lambert_fit", "tsai_shah", "learned", "lambert_fit@learned"]
        stages = sorted({stage for _, stage in rows},
                        key=lambda st: (order.index(st) if st in order else len(order), st))
        for stage in stages:
            columns.append((name, stage, "heightfield_rel"))
            if any("surface_rel" in r for (_, s), r in rows.items() if s == stage):
                columns.append((name, stage, "surface_rel"))
            if any(light_error(r, e) is not None for e in manifest
                   for (v, s), r in rows.items() if v == e["name"] and s == stage):
                columns.append((name, stage, "light_error"))

    def value(entry: dict, column: tuple[str, str, str]) -> float | None:
        name, stage, figure = column
        row = settings[name].get((entry["name"], stage))
        if row is None:
            return None
        return light_error(row, entry) if figure == "light_error" else row.get(figure)

    label = {"heightfield_rel": "heights", "surface_rel": "fluid", "light_error": "light err"}
    print("| video | " + " | ".join(f"{n} {s} {label[f]}" for n, s, f in columns) + " |")
    print("| --- |" + " ---: |" * len(columns))
    for entry in manifest:
        digits = [1 if c[2] == "light_error" else 2 for c in columns]
        print(f"| {entry['name']} | " + " | ".join(
            cell(value(entry, c), d) for c, d in zip(columns, digits, strict=True)) + " |")
    oblique = [e for e in manifest if not e["across_light"]]
    across = [e for e in manifest if e["across_light"]]
    for title, entries in (("mean, oblique seas", oblique), ("across the light", across)):
        print(f"| **{title}** | " + " | ".join(
            f"**{cell(mean([value(e, c) for e in entries]), 1 if c[2] == 'light_error' else 2)}**"
            for c in columns) + " |")

    print("\n| setting | stage | mean photometric residual | mean true error (heights) |")
    print("| --- | --- | ---: | ---: |")
    for name, rows in settings.items():
        for stage in sorted({s for _, s in rows}):
            chosen = [r for (_, s), r in rows.items() if s == stage]
            residual = mean([r.get("photometric_residual") for r in chosen])
            error = mean([r["heightfield_rel"] for r in chosen])
            print(f"| {name} | {stage} | {cell(residual, 3)} | {cell(error, 3)} |")


if __name__ == "__main__":
    main()
