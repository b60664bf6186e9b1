"""`bake study`: error against run time, per backend and sampler, so settings are chosen from evidence.

A study bakes hemisphere AO at a scene's receivers with each method (ray backend with Sobol RQMC or plain
random points; the depth-peel backend at two resolutions) over a sweep of samples, times each run (wall
seconds of `estimator.estimate`, this machine), and measures its RMS error against a reference: exact
form factors for the analytic scenes (docs/references.md: a sphere over a plane, Quilez; a table top over a
floor, Howell B-3), else the ray backend at REFERENCE_SAMPLES. Each method's log-log slope of error against
seconds is fitted by least squares (plain Monte Carlo falls as seconds^-0.5; RQMC faster while the
integrand's discontinuities allow; peel flattens at its discretisation floor). The adaptive modes are
checked too: the RMS error each `target_rms_error` / `target_error` promised against the one it achieved.
For a level with a field object, the field's error on the floor against voxel size and samples, per
backend (`field_sweep`). Outputs: `study.json`, `study.png` (matplotlib, Agg) and a table.
"""
from __future__ import annotations

import dataclasses
import io
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .ao import analytic, estimator, sampling
from .raytrace import rays
from .extras import require
from .files import BakeError

#: Scenes built in code, each with its exact reference.
SCENES = ("sphere-plane", "table")
#: Samples of the sweep, per backend (the peel's renders are slow on a software rasterizer).
RAY_SAMPLES = (16, 32, 64, 128, 256, 512, 1024)
PEEL_SAMPLES = (16, 32, 64, 128, 256)
PEEL_RESOLUTIONS = (256, 1024)
#: A level's reference: the ray backend at this many samples per receiver.
REFERENCE_SAMPLES = 4096
#: Adaptive targets checked (RMS of the receivers' errors).
TARGETS = (0.02, 0.01, 0.005)
#: A level's field object: voxel sizes (world units) and samples swept, per backend.
FIELD_VOXELS = (0.25, 0.125, 0.0625)
FIELD_SAMPLES = (64, 256)


@dataclass
class Scene:
    """Receivers (points (n, 3) world, unit normals) against a ray scene, and the reference AO interval per
    receiver [lo, hi] (equal unless a tessellation bounds it; None: traced at REFERENCE_SAMPLES)."""

    name: str
    scene: rays.RayScene
    points: np.ndarray
    normals: np.ndarray
    lo: np.ndarray | None = None
    hi: np.ndarray | None = None


def _quad(lo, hi, z):
    v = np.array([[lo[0], lo[1], z], [hi[0], lo[1], z], [hi[0], hi[1], z], [lo[0], hi[1], z]], float)
    return v, np.array([[0, 1, 2], [0, 2, 3]]), np.tile([0.0, 0.0, 1.0], (4, 1))


def analytic_scene(name: str, receivers: int = 10000, seed: int = 0) -> Scene:
    """sphere-plane: a unit icosphere (5 subdivisions) at height 1.5 over a ground, receivers on the ground
    outside its footprint; the tessellated sphere lies between the balls of its inscribed radius and 1, so
    AO lies in [1 - F(1), 1 - F(r_in)]. table: a 2 x 1 top at height 1 over a floor (exact)."""
    import trimesh

    rng = np.random.default_rng(seed)
    xy = rng.uniform(-4.0, 4.0, (receivers * 2, 2))
    ground = _quad((-8, -8), (8, 8), 0.0)
    if name == "sphere-plane":
        s = trimesh.creation.icosphere(5, radius=1.0)
        centre = np.array([0.0, 0.0, 1.5])
        xy = xy[np.hypot(xy[:, 0], xy[:, 1]) > 1.05][:receivers]
        r_in = float(np.min(np.abs(np.einsum("ij,ij->i", s.face_normals, s.vertices[s.faces[:, 0]]))))
        scene = rays.build_scene([(s.vertices + centre, s.faces, s.vertex_normals), ground])
        pts = np.c_[xy, np.zeros(len(xy))]
        to_c = centre - pts
        d = np.linalg.norm(to_c, axis=1)
        theta = np.arccos(to_c[:, 2] / d)
        lo, hi = 1.0 - analytic.sphere(d, 1.0, theta), 1.0 - analytic.sphere(d, r_in, theta)
    elif name == "table":
        xy = xy[:receivers]
        scene = rays.build_scene([_quad((-1, -0.5), (1, 0.5), 1.0), ground])
        pts = np.c_[xy, np.zeros(len(xy))]
        lo = hi = 1.0 - analytic.parallel_rectangle(xy[:, 0], xy[:, 1], -1.0, 1.0, -0.5, 0.5, 1.0)
    else:
        raise BakeError(f"study: unknown scene {name!r} (one of {', '.join(SCENES)}, or a level file)")
    return Scene(name, scene, pts, np.tile([0.0, 0.0, 1.0], (len(pts), 1)), lo, hi)


def level_scene(level, receivers: int = 10000, seed: int = 0) -> Scene:
    """A level's structural and rigid objects as one occluder scene, receivers at up to `receivers` of their
    vertices (seeded choice); the reference is traced (`reference`)."""
    objs = [o for o in level.objects if len(o.faces) and not o.skinned]
    if not objs:
        raise BakeError(f"study: {level.name}: no mesh to study")
    scene = rays.build_scene((o.vertices, o.faces, o.normals) for o in objs)
    pts = np.concatenate([o.vertices for o in objs])
    nrm = np.concatenate([o.normals for o in objs])
    pick = np.sort(np.random.default_rng(seed).choice(len(pts), min(receivers, len(pts)), replace=False))
    return Scene(level.name, scene, pts[pick], nrm[pick])


def _settings(**kw) -> estimator.RaySettings:
    # Inside tests are not what a study compares (they cost the same for every method).
    return estimator.RaySettings(inside_threshold=None, **kw)


def _error(sc: Scene, ao: np.ndarray) -> float:
    """RMS over receivers of the distance from each estimate to its reference interval."""
    err = np.maximum(sc.lo - ao, ao - sc.hi)
    return float(np.sqrt(np.mean(np.maximum(err, 0.0) ** 2)))


def reference(sc: Scene, jobs: int) -> Scene:
    """The scene with a traced reference where it has no exact one (ray backend, REFERENCE_SAMPLES)."""
    if sc.lo is not None:
        return sc
    est = estimator.estimate(sc.scene, sc.points, sc.normals, sampling.object_key(1, "reference"),
                             _settings(samples=REFERENCE_SAMPLES, seed=1), jobs)
    return dataclasses.replace(sc, lo=est.ao, hi=est.ao)


def _run(sc: Scene, settings: estimator.RaySettings, jobs: int) -> dict:
    key = sampling.object_key(settings.seed, "study")
    start = time.perf_counter()
    est = estimator.estimate(sc.scene, sc.points, sc.normals, key, settings, jobs)
    seconds = time.perf_counter() - start
    return {"samples": settings.samples, "seconds": seconds, "rays": int(est.rays), "rms_error": _error(sc, est.ao),
            "rms_se": float(np.sqrt(np.mean(est.se ** 2)))}


def slope(points: list[dict], x: str = "seconds") -> float:
    """Least-squares slope of log(rms_error) against log(x) over a method's runs (NaN with under 2)."""
    ok = [p for p in points if p["rms_error"] > 0 and p[x] > 0]
    if len(ok) < 2:
        return math.nan
    return float(np.polyfit(np.log([p[x] for p in ok]), np.log([p["rms_error"] for p in ok]), 1)[0])


def methods(peel: bool = True) -> list[tuple[str, dict, tuple[int, ...]]]:
    """(label, settings, samples swept) per method of a study."""
    out = [("ray sobol", {"backend": "ray", "sampler": "sobol"}, RAY_SAMPLES),
           ("ray random", {"backend": "ray", "sampler": "random"}, RAY_SAMPLES)]
    if peel:
        out += [(f"peel sobol {r}", {"backend": "peel", "sampler": "sobol", "peel_resolution": r}, PEEL_SAMPLES)
                for r in PEEL_RESOLUTIONS]
        out.append((f"peel random {PEEL_RESOLUTIONS[0]}",
                    {"backend": "peel", "sampler": "random", "peel_resolution": PEEL_RESOLUTIONS[0]}, PEEL_SAMPLES))
    return out


def run(sc: Scene, jobs: int = 1, peel: bool = True, progress=None) -> dict:
    """The study of one scene: every method's sweep (`methods`), its slopes, and the adaptive checks."""
    sc = reference(sc, jobs)
    out = {"scene": sc.name, "receivers": len(sc.points), "triangles": sc.scene.triangles,
           "reference": "exact" if sc.name in SCENES else f"ray sobol {REFERENCE_SAMPLES} samples",
           "methods": {}, "adaptive": []}
    for label, kw, sweep in methods(peel):
        _run(sc, _settings(samples=sweep[0], **kw), jobs)  # warm-up: first calls load compiled code and GL
        runs = []
        for n in sweep:
            runs.append(_run(sc, _settings(samples=n, **kw), jobs))
            if progress:
                progress(label, runs[-1])
        out["methods"][label] = {"settings": kw, "runs": runs, "slope_seconds": slope(runs),
                                 "slope_samples": slope(runs, "samples")}
    for target in TARGETS:
        for mode in ("target_rms_error", "target_error"):
            r = _run(sc, _settings(samples=16, max_samples=4096, **{mode: target}), jobs)
            out["adaptive"].append({"mode": mode, "target": target, "achieved_rms_error": r["rms_error"],
                                    "reported_rms_se": r["rms_se"], "seconds": r["seconds"], "rays": r["rays"]})
    return out


def field_sweep(level, settings_for, name: str | None = None, jobs: int = 1, peel: bool = True,
                spacing: float = 0.05, reference_samples: int = REFERENCE_SAMPLES) -> dict:
    """A field object's error against run time (the first of the level's ao_fields tasks, or `name`): baked
    at FIELD_VOXELS x FIELD_SAMPLES per backend, read on the floor under and around it (normal +y, a point
    every `spacing`), against Embree's hemisphere AO from the object alone at `reference_samples` (the
    truth) and the 2-band value at the same points with no grid (a perfect grid's: the representation's
    own error); and the error of no field at all (AO 1). Per run: voxel, samples, backend, nodes, rays, seconds, RMS and max |field - truth|, RMS
    |field - 2-band|."""
    from .fields import field as field_mod, moments, stage as fields_stage
    from .geometry import affine
    from .tasks import occluder_scene

    todo = fields_stage.tasks(level, settings_for)
    task = next((t for t in todo if name is None or t.name == name), None)
    if task is None:
        raise BakeError(f"study: {level.name}: no field object{f' {name!r}' if name else ''} to study")
    obj, base = task.objects[0], task.settings
    scene = occluder_scene([obj])  # the truth, in the world
    baked_in = occluder_scene(task.scene_objects)  # the bake's own frame (a self-AO task's: at the origin)
    grid, _ = fields_stage.object_grid(obj, base)
    world = grid.corners() @ obj.linear.T + obj.translation
    xs = np.arange(world[:, 0].min(), world[:, 0].max(), spacing)
    zs = np.arange(world[:, 2].min(), world[:, 2].max(), spacing)
    x, z = np.meshgrid(xs, zs, indexing="ij")
    pts = np.stack([x.ravel(), np.full(x.size, obj.vertices[:, 1].min()), z.ravel()], 1)
    up = np.tile([0.0, 1.0, 0.0], (len(pts), 1))
    ref = {"distance": base.distance, "falloff": base.falloff, "samples": reference_samples}
    truth = estimator.estimate(scene, pts, up, sampling.object_key(99, "truth"), estimator.RaySettings(**ref))
    keep = ~truth.inside  # floor points inside a leg
    pts, up, truth_ao = pts[keep], up[keep], truth.ao[keep]
    two = moments.visibility(scene, pts, dataclasses.replace(base, **ref), sampling.object_key(99, "two"))
    two_ao = field_mod.evaluate(two.values, up)
    out = {"object": task.name, "points": len(pts), "distance": base.distance,
           "two_band_rms_error": float(np.sqrt(np.mean((two_ao - truth_ao) ** 2))),
           "no_field_rms_error": float(np.sqrt(np.mean((1.0 - truth_ao) ** 2))), "runs": []}
    for backend in ("ray", "peel") if peel else ("ray",):
        for voxel in FIELD_VOXELS:
            for samples in FIELD_SAMPLES:
                s = dataclasses.replace(base, voxel_size=voxel, samples=samples, backend=backend)
                start = time.perf_counter()
                res = fields_stage.bake(dataclasses.replace(task, settings=s), jobs, scene=baked_in, measure=False)
                seconds = time.perf_counter() - start
                g = res.grid
                f = field_mod.Field(task.name, res.values.reshape(g.dims[::-1] + (4,)), g.lo, g.hi,
                                    affine(obj.linear, obj.translation), base.distance, base.falloff)
                got = field_mod.ao([f], pts, up)
                err = got - truth_ao
                out["runs"].append({"backend": backend, "voxel": res.voxel, "samples": samples, "nodes": g.count,
                                    "rays": int(res.rays), "seconds": seconds,
                                    "rms_error": float(np.sqrt(np.mean(err ** 2))), "max_error": float(np.abs(err).max()),
                                    "rms_vs_two_band": float(np.sqrt(np.mean((got - two_ao) ** 2)))})
    return out


def table(study: dict) -> str:
    """The study as text: per method its slopes and runs, then the adaptive checks."""
    lines = [f"study {study['scene']}: {study['receivers']} receivers, {study['triangles']} triangles, "
             f"reference {study['reference']}",
             f"{'method':<18}{'samples':>8}{'seconds':>10}{'rays':>11}{'rms error':>11}{'rms SE':>9}"]
    for label, m in study["methods"].items():
        for r in m["runs"]:
            lines.append(f"{label:<18}{r['samples']:>8}{r['seconds']:>10.3f}{r['rays']:>11}"
                         f"{r['rms_error']:>11.5f}{r['rms_se']:>9.5f}")
        lines.append(f"{label:<18} slope of error: {m['slope_seconds']:.3f} against seconds, "
                     f"{m['slope_samples']:.3f} against samples")
    lines.append(f"{'adaptive mode':<18}{'target':>8}{'achieved':>10}{'reported SE':>12}{'seconds':>9}")
    for a in study["adaptive"]:
        lines.append(f"{a['mode']:<18}{a['target']:>8.4f}{a['achieved_rms_error']:>10.5f}"
                     f"{a['reported_rms_se']:>12.5f}{a['seconds']:>9.3f}")
    if study.get("fields"):
        lines.append(field_table(study["fields"]))
    return "\n".join(lines)


def field_table(fs: dict) -> str:
    """A `field_sweep` as text."""
    lines = [f"field {fs['object']}: {fs['points']} floor points, D = {fs['distance']:g}; 2-band without a grid "
             f"against the truth: RMS {fs['two_band_rms_error']:.4f}; no field: {fs['no_field_rms_error']:.4f}",
             f"{'backend':<8}{'voxel':>8}{'samples':>8}{'nodes':>8}{'rays':>11}{'seconds':>9}"
             f"{'rms error':>11}{'max':>8}{'rms vs 2-band':>14}"]
    for r in fs["runs"]:
        lines.append(f"{r['backend']:<8}{r['voxel']:>8.4f}{r['samples']:>8}{r['nodes']:>8}{r['rays']:>11}"
                     f"{r['seconds']:>9.2f}{r['rms_error']:>11.4f}{r['max_error']:>8.4f}{r['rms_vs_two_band']:>14.4f}")
    return "\n".join(lines)


def plot_png(study: dict) -> bytes:
    """Log-log error against seconds, one line per method with its fitted slope; the adaptive modes'
    achieved errors against their targets beside it."""
    require("matplotlib", "bake study's plot")
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(11, 4.5), gridspec_kw={"width_ratios": [2, 1]})
    for label, m in study["methods"].items():
        runs = m["runs"]
        ax.loglog([r["seconds"] for r in runs], [max(r["rms_error"], 1e-7) for r in runs], "o-",
                  label=f"{label} (slope {m['slope_seconds']:.2f})")
    ax.set_xlabel("seconds (this machine)")
    ax.set_ylabel(f"RMS error against {study['reference']}")
    ax.set_title(f"{study['scene']}: {study['receivers']} receivers")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    for mode, marker in (("target_rms_error", "o"), ("target_error", "s")):
        pts = [a for a in study["adaptive"] if a["mode"] == mode]
        bx.loglog([a["target"] for a in pts], [a["achieved_rms_error"] for a in pts], marker, label=mode)
    lim = [min(TARGETS) / 2, max(TARGETS) * 2]
    bx.loglog(lim, lim, "k--", lw=0.8, label="achieved = target")
    from matplotlib.ticker import NullFormatter

    bx.xaxis.set_minor_formatter(NullFormatter())  # after the log scale is set: it resets formatters
    bx.set_xlabel("target")
    bx.set_ylabel("achieved RMS error")
    bx.set_title("adaptive: predicted against achieved")
    bx.grid(True, which="both", alpha=0.3)
    bx.legend(fontsize=8)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, metadata={"Software": None})
    plt.close(fig)
    return buf.getvalue()


def write(study: dict, out: Path) -> tuple[Path, Path]:
    """study.json and study.png into OUT (atomically); report.html there, if any, is re-rendered with the plot."""
    import json

    from . import report
    from .files import atomic_write

    out.mkdir(parents=True, exist_ok=True)
    png = plot_png(study)
    atomic_write(out / "study.json", (json.dumps(study, indent=1) + "\n").encode())
    atomic_write(out / "study.png", png)
    rep = out / "report.json"
    if rep.is_file():
        atomic_write(out / "report.html", report.html_bytes(json.loads(rep.read_text()), report.study_pictures(out)).encode())
    return out / "study.json", out / "study.png"

