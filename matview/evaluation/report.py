"""The evaluation's report: the aggregate per method (`aggregate`, `finish_report`, which adds
the selection's cross-validation), and the Markdown table written beside the JSON
(`markdown_table`)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

from matview.capture.photo_guidance import DEFAULT_ITERATIONS
from matview.capture.selection import cross_validate
from matview.evaluation.figures import METHOD_NAMES
from matview.evaluation.metrics import METRICS, mean_metrics


def aggregate(materials: Sequence[dict[str, Any]]) -> dict[str, dict[str, float]]:
    """Per method, each metric averaged over the materials that have it (+ "count")."""
    out: dict[str, dict[str, float]] = {}
    names = [name for name in METHOD_NAMES if any(name in m["methods"] for m in materials)]
    for name in names:
        rows = [m["methods"][name] for m in materials if name in m["methods"]]
        out[name] = {**mean_metrics(rows), "count": len(rows)}
    return out


def _capture_size_note(settings: dict[str, Any]) -> str:
    size = settings.get("capture_size")
    return "" if not size or size == settings["size"] else f" (captured at {size}², area-averaged to {settings['size']}²)"


def _guidance_note(settings: dict[str, Any]) -> str:
    notes = []
    if settings.get("photo_guidance"):
        note = f"photo guidance {settings['photo_guidance']:g}"
        if "photo_guidance_iterations" in settings:  # reports before it was a setting ran 8
            note += f" ({settings['photo_guidance_iterations'] or DEFAULT_ITERATIONS} iterations"
            note += ", warm start)" if settings.get("photo_guidance_warm_start") else ")"
        notes.append(note)
    if settings.get("fit_exposure"):
        notes.append("fitted exposure")
    if settings.get("guidance_scale", 1.0) != 1.0:
        notes.append(f"classifier-free guidance {settings['guidance_scale']:g}")
    return "".join(f", {note}" for note in notes)


def markdown_table(report: dict[str, Any]) -> str:
    """The aggregate table (one row per method) as Markdown, with a header line naming the
    model, variant, materials and settings."""
    settings = report["settings"]
    header = (f"Model: {report['model']}; variant {settings['variant']}; {report['aggregate_count']} materials "
              f"({report['inputs']['photo']} real photos, {report['inputs']['rendered']} rendered inputs); "
              f"{settings['num_seeds']} seeds × {settings['steps']} {settings['sampler']} steps at {settings['size']}²"
              f"{_capture_size_note(settings)}{_guidance_note(settings)}; "
              f"camera distance {settings['camera_distance']}; LPIPS on {'linear' if settings['lpips_gamma'] == 1.0 else 'gamma ' + str(settings['lpips_gamma'])} "
              f"clipped renders, {settings['dome_lights']} dome lights ({report.get('dome_renderer', 'torch')} renderer).")
    columns = ["method", "LPIPS dome", "LPIPS input", "RMSE diffuse", "RMSE specular", "RMSE roughness",
               "RMSE normals", "normal angle (°)"]
    lines = [header, "", "| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    for name, metrics in report["aggregate"].items():
        cells = [METHOD_NAMES[name]] + [f"{metrics[m]:.4f}" if m != "normal_angle_deg" else f"{metrics[m]:.2f}" for m in METRICS]
        lines.append("| " + " | ".join(cells) + " |")
    selection = report.get("selection")
    if selection:
        lines += ["", f"Selection, leave-one-material-out over {selection['materials']} materials (the learned ranker "
                  "is fitted on the other materials' oracle picks, `matview.capture.selection.cross_validate`):", "",
                  "| ranker | LPIPS dome of its pick | picks the oracle | gap to the oracle closed |", "|---|---|---|---|"]
        for name, row in selection["rankers"].items():
            closed = "n/a" if row["gap_closed"] is None else f"{100 * row['gap_closed']:.0f} %"
            lines.append(f"| {name} | {row[selection['metric']]:.4f} | {row['oracle_hits']}/{selection['materials']} | {closed} |")
    return "\n".join(lines) + "\n"



def finish_report(report: dict[str, Any]) -> None:
    materials = report["materials"]
    report["aggregate"] = aggregate(materials) if materials else {}
    report["aggregate_count"] = len(materials)
    report["inputs"] = {kind: sum(m["input"] == kind for m in materials) for kind in ("photo", "rendered")}
    finite = [m["seconds"] for m in materials if math.isfinite(m["seconds"])]
    report["seconds"] = round(sum(finite), 3)
    with_features = [m for m in materials if m.get("replicates") and all("features" in r for r in m["replicates"])
                     and len(m["replicates"]) >= 2]
    if len(with_features) >= 2:
        report["selection"] = cross_validate(with_features)
