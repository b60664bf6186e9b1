"""report.json and report.html: per stage and object, time, rays, rays/s, error (mean and p95), skips."""
from __future__ import annotations

import base64
import html
import math

import numpy as np

from .stage import Row


def error_stats(se: np.ndarray) -> dict:
    """Mean and 95th percentile of standard errors (0 for none)."""
    return {"mean_se": float(se.mean()) if se.size else 0.0,
            "p95_se": float(np.percentile(se, 95)) if se.size else 0.0}


def _noise(rows: list[Row]) -> dict:
    """Noise figures of rows: mean and p95 of all their receivers' standard errors; none for a stage whose
    rows carry no noise."""
    noise = [r.noise for r in rows if r.noise is not None]
    return error_stats(np.concatenate(noise)) if noise else {}


def _representation(rows: list[Row]) -> dict:
    """Totals of rows' representation errors: points, the point-weighted RMS, mean, share too dark and
    references' mean SE, the largest per-object RMS, p95 and max; none for a stage whose rows measure none."""
    reps = [r.representation for r in rows if r.representation is not None]
    if not reps:
        return {}
    points = sum(r["points"] for r in reps)
    weighted = {k: sum(r[k] * r["points"] for r in reps) / points if points else 0.0
                for k in ("mean", "mean_se", "too_dark")}
    rms = math.sqrt(sum(r["rms"] ** 2 * r["points"] for r in reps) / points) if points else 0.0
    raw, bound = (math.sqrt(sum(r[k] ** 2 * r["points"] for r in reps) / points) if points else 0.0
                  for k in ("rms_raw", "rms_bound"))
    return {"representation": {"points": points, "rms": rms, "rms_raw": raw, "rms_bound": bound, **weighted,
                               "rms_max": max(r["rms"] for r in reps),
                               "p95_max": max(r["p95"] for r in reps), "max": max(r["max"] for r in reps)}}


def _object_row(task, res, row: Row) -> dict:
    return {"name": task.name, "instances": [o.name for o in task.objects],
            "occluders": "structural" if task.structural else "self", "occluder_objects": len(task.occluders),
            "rays": int(res.rays), "seconds": round(res.seconds, 6),
            "rays_per_second": res.rays / res.seconds if res.seconds > 0 else 0.0, "cached": res.cached,
            **row.fields, **(error_stats(row.noise) if row.noise is not None else {}),
            **({"representation": row.representation} if row.representation is not None else {})}


def stage_stats(stage, rows: list[tuple]) -> dict:
    """A stage's totals that hold no timings (the manifest's): tasks, objects, its `counts` summed, noise
    and representation error totals, and its flags (`Stage.flags`), in task order."""
    table = [res.row() for _, res in rows]
    flags = [f for t, res in rows for f in stage.flags(t, res)] if stage.flags else []
    return {"tasks": len(rows), "objects": sum(len(t.objects) for t, _ in rows),
            **{k: sum(r.fields[k] for r in table) for k in stage.counts}, **_noise(table),
            **_representation(table), "flags": flags}


def build(plan, results: dict[str, list[tuple]], walls: dict[str, float], jobs: int, seconds: float,
          stats: dict[str, dict], entries: dict[str, dict]) -> dict:
    """The report of one run. Cached tasks cost 0 rays and 0 s this run and say so; their errors still count.

    Per object, seconds is that task's own time; a stage's total is its wall-clock time (tasks overlap).
    A result's `row()` gives its stage's own fields and its error figures (`bake.stage.Row`); the stage's
    `counts` are summed in its totals. stats: each stage's `stage_stats`; entries: more per-stage entries
    (the lightmap pages, the files). Warnings: the import's, then the stages'.
    """
    stages = {}
    warnings = list(plan.level.warnings) + plan.warnings
    for sp in plan.stages:
        if sp.skipped:
            stages[sp.name] = {"status": "skipped", "reason": sp.skipped}
            continue
        rows = results[sp.name]
        objects = [_object_row(task, res, res.row()) for task, res in rows]
        for _, res in rows:
            warnings += res.warnings
        ray_total = sum(o["rays"] for o in objects)
        secs = walls[sp.name]
        stages[sp.name] = {
            "status": "ran", "objects": objects,
            "totals": {"objects": len(objects), "baked": sum(not o["cached"] for o in objects),
                       "cached": sum(o["cached"] for o in objects), "rays": ray_total, "seconds": round(secs, 6),
                       "rays_per_second": ray_total / secs if secs > 0 else 0.0,
                       **{k: v for k, v in stats[sp.name].items() if k not in ("tasks", "objects", "flags")}},
            **entries.get(sp.name, {}),
        }
    flags = [f"{name}: {f}" for name in stages for f in stats.get(name, {}).get("flags", [])]
    return {"level": plan.level.name, "input": str(plan.level.path), "out": str(plan.out), "jobs": jobs,
            "seconds": round(seconds, 6), "flags": flags, "warnings": warnings, "stages": stages}


def summary_rows(report: dict) -> list[list[str]]:
    """The end-of-bake table: per stage objects (baked/cached), rays, time, rays/s, the noise (mean and p95
    standard error) and the representation error (RMS); '-' where a stage has no such figure."""
    rows = [["stage", "objects", "baked", "cached", "rays", "seconds", "Mrays/s", "mean se", "p95 se",
             "repr rms"]]
    for name, st in report["stages"].items():
        if st["status"] == "skipped":
            rows.append([name, "-", "-", "-", "-", "-", "-", "-", "-", f"skipped: {st['reason']}"])
            continue
        t = st["totals"]
        noise = [f"{t['mean_se']:.4f}", f"{t['p95_se']:.4f}"] if "mean_se" in t else ["-", "-"]
        # The figure with the trace's noise taken out, and as measured: it never reads 0 alone.
        representation = (f"{t['representation']['rms']:.4f} ({t['representation']['rms_raw']:.4f} raw, "
                          f"<= {t['representation']['rms_bound']:.4f})") if "representation" in t else "-"
        rows.append([name, str(t["objects"]), str(t["baked"]), str(t["cached"]), f"{t['rays']:,}",
                     f"{t['seconds']:.2f}", f"{t['rays_per_second'] / 1e6:.2f}", *noise, representation])
    return rows


def format_table(rows: list[list[str]]) -> str:
    """Left-aligned columns separated by two spaces."""
    widths = [max(len(r[i]) if i < len(r) else 0 for r in rows) for i in range(len(rows[0]))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in rows)


def _flatten(row: dict) -> dict:
    """A report row with nested mappings (seam statistics) spread into "key.sub" columns."""
    out = {}
    for k, v in row.items():
        if isinstance(v, dict):
            out.update({f"{k}.{sub}": x for sub, x in v.items()})
        else:
            out[k] = v
    return out


def _figures(pictures: list[tuple[str, bytes]]) -> str:
    """(caption, PNG bytes) pictures as figures with data URIs."""
    return "".join(f"<figure style='display:inline-block;margin:4px'><img src='data:image/png;base64,"
                   f"{base64.b64encode(png).decode()}'><figcaption>{html.escape(caption)}</figcaption></figure>"
                   for caption, png in pictures)


def html_bytes(report: dict, pictures: list[tuple[str, bytes]] = (), lead: list[tuple[str, bytes]] = (),
               block: str = "") -> str:
    """A self-contained HTML page of the report: the flags and what this run baked or took from the cache,
    `lead` pictures (views of the level), `block` (raw HTML: the 3D view), the summary, one table per stage
    (an object's row is #row-<name>), then `pictures` (caption, PNG bytes; lightmap pages, plots, fields),
    pictures embedded as data URIs."""
    esc = html.escape
    parts = [f"<!doctype html><meta charset=utf-8><title>bake report: {esc(report['level'])}</title>",
             "<style>body{font:14px sans-serif}table{border-collapse:collapse;margin:1em 0}"
             "td,th{border:1px solid #ccc;padding:2px 6px;text-align:right}td:first-child{text-align:left}</style>",
             f"<h1>{esc(report['level'])}</h1><p>{report['seconds']:.2f} s, {report['jobs']} job(s)</p>"]
    if report.get("flags"):
        parts.append(f"<h2 style='color:#b00'>{len(report['flags'])} flag(s)</h2><ul>"
                     + "".join(f"<li style='color:#b00'>{esc(f)}</li>" for f in report["flags"]) + "</ul>")
    ran = [(n, st["totals"]) for n, st in report["stages"].items() if st["status"] == "ran"]
    parts.append("<p>this run: " + "; ".join(f"{esc(n)} baked {t['baked']}, cached {t['cached']}" for n, t in ran)
                 + "</p>")
    if lead:
        parts.append("<h2>the level</h2>" + _figures(lead))
    parts.append(block)

    def table(rows, ids=None):
        head = "".join(f"<th>{esc(c)}</th>" for c in rows[0])
        body = "".join((f"<tr id='row-{esc(ids[k])}'>" if ids else "<tr>")
                       + "".join(f"<td>{esc(str(c))}</td>" for c in r) + "</tr>" for k, r in enumerate(rows[1:]))
        return f"<table><tr>{head}</tr>{body}</table>"

    parts.append(table(summary_rows(report)))
    for w in report["warnings"]:
        parts.append(f"<p>warning: {esc(w)}</p>")
    for name, st in report["stages"].items():
        if st["status"] != "ran":
            continue
        flat = [_flatten(o) for o in st["objects"]]
        # Columns of every row in first-seen order (a cached object has no phase timings).
        cols = list(dict.fromkeys(c for o in flat for c, v in o.items() if isinstance(v, (int, float, str))))
        rows = [cols] + [[f"{o[c]:.4g}" if isinstance(o.get(c), float) else o.get(c, "") for c in cols]
                         for o in flat]
        parts.append(f"<h2>{esc(name)}</h2>" + table(rows, [o["name"] for o in flat]))
        if st.get("pages"):
            keys = ["file", "width", "height", "covered_texels", "filled_texels"]
            parts.append("<h3>pages</h3>" + table([keys] + [[p[k] for k in keys] for p in st["pages"]]))
    if pictures:
        parts.append("<h2>pictures</h2>" + _figures(pictures))
    return "\n".join(parts) + "\n"


def study_pictures(out) -> list[tuple[str, bytes]]:
    """`bake study`'s plot (OUT/study.png) as a report picture when a study ran in OUT."""
    from pathlib import Path

    png = Path(out) / "study.png"
    return [("bake study: error against seconds", png.read_bytes())] if png.is_file() else []
