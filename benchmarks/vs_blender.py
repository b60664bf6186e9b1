"""Our AO bake against Blender's Cycles AO bake at equal noise, for lightmaps and for vertex AO (issue 14).

For each level: a structural-only copy (our structural AO sees only structural occluders; Blender sees
every object in its scene), then the same quantity on both sides (binary occlusion within `--distance`,
cosine weighted: our falloff 0, Cycles' AO pass with the world's AO distance), 2 threads each:

- **ours**: `bake level` (a subprocess of this interpreter, fresh output folder, no cache) of lightmap_ao
  alone, and of vertex_ao alone (structural receivers, `coarse: warn` so every object keeps its `_AO`),
  at `--our-samples` x `--seeds`. Time: the stage's `seconds` from the report, and the process's wall.
- **Blender**: `vs_blender_cycles.py` under `--blender-python` on OUR baked level.glb (the same UV layout,
  the same vertices), at `--blender-samples` x `--seeds`. Time: the `bpy.ops.object.bake` call (import
  reported apart, and the process's wall).
- **Noise** of one side at one sample count: RMS over the compared values of (seed a - seed b) / sqrt(2).
  Lightmaps compare the texels we cover (not found inside geometry) that Blender also baked (a texel
  centre inside a triangle; ours are conservative), vertices our unique receivers (position + normal) that
  Blender's vertices match, less those where the two sides' best estimates differ by more than
  `OUTLIER` (geometry they treat differently, below). The fitted noise is that RMS sigma-clipped at
  `CLIP` x RMS: ray noise has light tails, so clipping leaves out almost none of it, while values that
  flip with the seed (our inside-geometry test of a vertex on a wall's foot, a buried vertex moved to
  another spot, a least-squares fit's surface points) sit far out and would otherwise set the RMS. The
  clipped share and the plain RMS over all values are printed too: the latter is the noise a user who
  re-bakes with another seed sees.
- **Equal noise**: per side, noise = c N^k (fitted in log-log) and time = t0 + t1 N (least squares), so
  each side's time at a common target noise (default: Blender's at its largest sample count); the ratio
  is Blender's time over ours. A target outside a side's measured noise range is extrapolated, marked `*`.
- **Agreement**: the mean of Blender minus ours (seed-averaged, largest sample counts) over all compared
  values and over the kept ones, with the kept ones' RMS less both sides' remaining noise; for
  lightmaps also over the interior texels (not on a chart's border, where the two footprints differ).
  Where both converge they should agree to ~0.005. Disagreeing values are faces that touch or overlap
  other geometry (a building's bottom on the ground, a wall's end coplanar with the wall it meets, a
  wall top under a roof slab): Cycles skips only the ray's own triangle, so a coplanar neighbour is hit
  at t = 0 (AO 0), where we start rays a small offset along the normal (the AO of the free side). Vertex
  AO is compared with our `point` method (AO at the vertex, Blender's quantity) and our default
  `least_squares` (values fitted over the faces: not the same quantity, so expect a bias).
- **Contention**: the machine may be shared; each timed run waits for idle CPUs and records the other
  processes' share of the CPUs meanwhile (`others`); a run they disturbed by more than `CONTENDED` is
  repeated (`ATTEMPTS` in all) and the least disturbed kept. numba compiles our loops on first use (cached on disk): an untimed warm-up bake comes first.

Usage: python benchmarks/vs_blender.py [LEVEL.glb ...] [--quick] [--work build/vs_blender]
       [--blender-python /tmp/bpyenv/bin/python] [--jobs 2] [--distance 2] [--seeds 1 2]
       [--our-samples 64 256] [--blender-samples 16 64] [--vertex-methods least_squares point]
       [--kinds lightmap vertex] [--json FILE] [--reuse]
Default levels: assets/market/market.glb. To measure a fixed revision, put its `bake` and `cli` first on
PYTHONPATH (both the bake subprocesses and this process import from there).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import resource
import shutil
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from bake import config, pipeline
from bake.formats import gltf, images
from bake.lightmaps import pages as lm_pages
from bake.lightmaps import stage as lm_stage
from bake.registry import STAGES
from bake.scene import add_mesh, load_level

ROOT = Path(__file__).resolve().parents[1]
CYCLES_SCRIPT = Path(__file__).with_name("vs_blender_cycles.py")
#: |Blender - ours| above which a value counts as an outlier: ~10 noise standard deviations at the
#: default sample counts, so only values the two sides compute differently.
OUTLIER = 0.25
#: Stages switched off while one is measured (the other ray stages, and the occluders' own views).
OFF = {"vertex_ao": "vertex_ao.receivers=[]", "lightmap_ao": "lightmap_ao.receivers=[]",
       "ao_fields": "ao_fields.receivers=[]", "character_ao": "character_ao.receivers=[]",
       "occluders": "occluders.sources=[]"}
#: Farthest extrapolation of a noise fit, as a multiple of the largest sample count measured.
REACH = 16
#: Sigma clipping of a side's noise: values beyond CLIP x RMS are not ray noise.
CLIP = 5.0
#: Share of the CPUs other processes may use while a bake is timed; above it the bake waits or reruns.
CONTENDED = 0.1
#: Tries at a timed run the others disturbed.
ATTEMPTS = 3
#: Longest wait for idle CPUs before a timed run, seconds.
MAX_WAIT = 300.0
#: What a timed run recorded beside its outputs: its command, wall seconds, the others' CPU share.
RUN_FILE = "vs_blender_run.json"
#: Position (metres) and normal tolerance when matching Blender's vertices to our receivers.
MATCH_TOLERANCE = 1e-3
#: Normals enter the match scaled by this, so a position within MATCH_TOLERANCE and a normal within 0.1 match.
NORMAL_WEIGHT = 0.01


@dataclass
class Run:
    """One bake: which side, its sample count and seed, its times, the values it produced (a page per
    index for lightmaps, one array of vertex values), ours: per-phase seconds."""

    side: str
    samples: int
    seed: int
    seconds: float
    wall: float
    values: dict[int, np.ndarray]
    phases: dict[str, float] = field(default_factory=dict)
    #: The other processes' share of the CPUs during the run (the machine may be shared).
    others: float = 0.0


# --- the levels ------------------------------------------------------------------------------------


def structural_copy(level: Path, cfg: config.Config, out: Path) -> Path:
    """The level's structural objects alone, in world space with their normals and tags (as
    assets/monastery/build.py writes a level), so Blender's scene holds exactly our occluders."""
    lev = load_level(level, cfg.tags)
    writer = gltf.Writer()
    kept = [o for o in lev.objects if "structural" in o.tags]
    if not kept:
        raise SystemExit(f"{level}: no structural objects")
    for o in kept:
        add_mesh(writer, o.name, o.vertices, o.faces, normals=o.normals,
                 extras={"bake": {"tags": sorted(o.tags)}})
    out.write_bytes(writer.glb())
    return out


def warm_up(work: Path, args) -> None:
    """Bake a box on a quad with both stages once, untimed: numba compiles our compiled loops on first
    use and caches them on disk, a cost of the first bake after an install, not of a bake."""
    writer = gltf.Writer()
    quad = np.array([[-4, 0, -4], [4, 0, -4], [4, 0, 4], [-4, 0, 4]], float)
    add_mesh(writer, "floor", quad, np.array([[0, 2, 1], [0, 3, 2]]), normals=np.tile([0.0, 1, 0], (4, 1)),
             extras={"bake": {"tags": ["structural"]}})
    box = np.array([[x, y, z] for x in (-1, 1) for y in (0, 2) for z in (-1, 1)], float)
    faces = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                      [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    add_mesh(writer, "box", box, faces, extras={"bake": {"tags": ["structural"]}})
    level = work / "warm_up.glb"
    level.write_bytes(writer.glb())
    for kind in ("lightmap", "vertex"):
        bake_ours(level, work / f"warm_up_{kind}", args.config,
                  stage_overrides(kind, "least_squares", 32, 0, args.distance), args.jobs)


def stage_overrides(kind: str, method: str | None, samples: int, seed: int, distance: float) -> list[str]:
    """`--set` assignments: the measured stage at (samples, seed, distance, falloff 0), the others off."""
    stage = "lightmap_ao" if kind == "lightmap" else "vertex_ao"
    sets = [v for k, v in OFF.items() if k != stage]
    sets += [f"{stage}.samples={samples}", f"{stage}.seed={seed}", f"{stage}.distance={distance}",
             f"{stage}.falloff=0"]
    if kind == "vertex":
        # Structural receivers see the structural occluders, as Blender's scene does; `warn` keeps the
        # walls' vertex AO in level.glb instead of handing them to the lightmaps.
        sets += ["vertex_ao.receivers=[structural]", "vertex_ao.coarse=warn", f"vertex_ao.method={method}"]
    return sets


# --- the machine ----------------------------------------------------------------------------------


def busy_seconds() -> float:
    """CPU seconds all processes have spent busy since boot (/proc/stat)."""
    user, nice, system, _idle, _iowait, irq, softirq, steal = map(int, Path("/proc/stat").read_text().split()[1:9])
    return (user + nice + system + irq + softirq + steal) / os.sysconf("SC_CLK_TCK")


def children_seconds() -> float:
    """CPU seconds this process's finished children have used."""
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def wait_idle(limit: float = MAX_WAIT) -> None:
    """Wait (at most `limit` s) until the others use under CONTENDED of the CPUs over a second: the
    machine may be shared, and a bake's time is only worth comparing on idle cores."""
    t_end = time.monotonic() + limit
    while True:
        b0 = busy_seconds()
        time.sleep(1.0)
        share = (busy_seconds() - b0) / os.cpu_count()
        if share < CONTENDED or time.monotonic() > t_end:
            if share >= CONTENDED:
                print(f"  (machine still {100 * share:.0f}% busy after {limit:.0f} s: measuring anyway)", flush=True)
            return
        time.sleep(4.0)


def measured(cmd: list[str], cwd: Path | None, out: Path, collect: Callable[[subprocess.CompletedProcess], dict],
             reuse: bool = False) -> tuple[dict, float, float]:
    """Run `cmd` on idle cores into the fresh folder `out`: (what `collect` reads from the finished run,
    wall seconds, the others' share of the CPUs meanwhile: the machine's busy time less the child's).
    A run the others disturbed by more than CONTENDED is run again (ATTEMPTS in all, after waiting for
    idle) and the least disturbed one kept: the outputs are the same bytes each time, only the times
    differ. The kept figures go into out/RUN_FILE; `reuse` takes them from there when `cmd` is the same."""
    path = out / RUN_FILE
    if reuse and path.is_file():
        kept = json.loads(path.read_text())
        if kept["command"] == cmd:
            return kept["data"], kept["wall"], kept["others"]
    best = None
    for attempt in range(ATTEMPTS):
        wait_idle()
        shutil.rmtree(out, ignore_errors=True)
        b0, c0, t0 = busy_seconds(), children_seconds(), time.perf_counter()
        done = subprocess.run(cmd, check=False, capture_output=True, text=True, cwd=cwd)
        wall = time.perf_counter() - t0
        others = max(0.0, (busy_seconds() - b0) - (children_seconds() - c0)) / (wall * os.cpu_count())
        if done.returncode:
            raise SystemExit(f"{Path(cmd[1]).name} failed ({done.returncode}): {done.stderr.strip()[-2000:]}")
        if best is None or others < best[2]:
            best = (collect(done), wall, others)
        if others < CONTENDED:
            break
        print(f"  (others used {100 * others:.0f}% of the CPUs during the run"
              f"{': again' if attempt < ATTEMPTS - 1 else ''})", flush=True)
    path.write_text(json.dumps({"command": cmd, "data": best[0], "wall": best[1], "others": best[2]}))
    return best


# --- our side --------------------------------------------------------------------------------------


def bake_ours(level: Path, out: Path, cfg_path: Path, sets: list[str], jobs: int,
              reuse: bool = False) -> tuple[dict, float, float]:
    """`bake level` in a fresh folder (a cached object would report 0 s); (report, process wall seconds,
    the other processes' share of the CPUs meanwhile)."""
    cmd = [sys.executable, "-m", "bake.cli", "level", str(level), "-c", str(cfg_path), "-o", str(out),
           "--jobs", str(jobs), "--json"] + [a for s in sets for a in ("--set", s)]
    # Run from the work folder: `-m` puts the current folder first on sys.path, and this process's `bake`
    # (PYTHONPATH or the installed one) must be the one that bakes, not a checkout's in the cwd.
    return measured(cmd, out.parent, out, lambda done: json.loads(done.stdout), reuse)


def read_pages(out: Path) -> dict[int, tuple[np.ndarray, dict]]:
    """Our lightmap pages: index -> (AO (H, W) float64, where each object piece sits [x, y, w, h])."""
    result = {}
    for exr in sorted((out / "lightmaps").glob("page_*.exr")):
        channels, header = images.read_exr(exr)
        result[int(exr.stem.split("_")[1])] = (channels["Y"].astype(np.float64),
                                               json.loads(header["bake_rectangles"]))
    return result


def valid_texels(out: Path, level: Path, cfg_path: Path, sets: list[str], pages: dict) -> dict[int, np.ndarray]:
    """Per page, the texels we baked: covered and not found inside geometry (those are filled from their
    chart, not traced). From the cached per-object results, found by re-planning with the same settings
    (the way tests/conftest.py reads them); a miss means the bake code changed during the run."""
    known = set(STAGES)
    cfg = config.with_overrides(config.load(cfg_path, known), sets, known)
    plan = pipeline.make_plan(load_level(level, cfg.tags), cfg, out)
    sp = next(s for s in plan.stages if s.name == lm_stage.NAME)
    masks = {k: np.zeros(page.shape, bool) for k, (page, _) in pages.items()}
    for task in sp.tasks:
        path = pipeline.cache_path(out, lm_stage.NAME, task.key)
        if not path.is_file():
            raise SystemExit(f"{task.name}: no cached result at {path}: did the bake code change meanwhile?")
        res = lm_stage.load_result(task, path.read_bytes())
        good = (res.flags & lm_stage.COVERED).astype(bool) & ~(res.flags & lm_stage.INVALID).astype(bool)
        step = good.shape[0] // res.layout.pieces
        for p, name in enumerate(lm_pages.piece_names(task.name, res.layout.pieces)):
            for k, (_, rects) in pages.items():
                if name in rects:
                    x, y, w, h = rects[name]
                    masks[k][y:y + h, x:x + w] |= good[p * step:(p + 1) * step]
    return masks


def receivers(level_glb: Path) -> tuple[np.ndarray, np.ndarray]:
    """Our baked vertices once per receiver (vertices sharing position and normal share a value): keys
    (R, 6) = position, NORMAL_WEIGHT * normal; their `_AO`."""
    doc = gltf.read(level_glb)
    keys, values = [], []
    for mesh in doc.json["meshes"]:
        for prim in mesh["primitives"]:
            attrs = prim["attributes"]
            if "_AO" not in attrs:
                continue
            pos = gltf.accessor(doc, attrs["POSITION"]).astype(np.float64)
            nrm = gltf.accessor(doc, attrs["NORMAL"]).astype(np.float64)
            keys.append(np.column_stack([pos, NORMAL_WEIGHT * nrm]))
            values.append(gltf.accessor(doc, attrs["_AO"]).astype(np.float64).ravel())
    keys, values = np.concatenate(keys), np.concatenate(values)
    _, first = np.unique(np.round(keys / (MATCH_TOLERANCE / 4)), axis=0, return_index=True)
    first.sort()
    return keys[first], values[first]


def our_runs(kind: str, method: str | None, level: Path, work: Path, args) -> tuple[list[Run], Path, dict]:
    """Our bakes at every (samples, seed); (runs, the level.glb of the first, per page its valid texels or,
    for vertices, {0: receiver keys})."""
    runs, first_out, domain = [], None, {}
    for samples in args.our_samples:
        for seed in args.seeds:
            tag = f"{kind}_{method}" if method else kind
            out = work / f"ours_{tag}_s{samples}_seed{seed}"
            sets = stage_overrides(kind, method, samples, seed, args.distance)
            report, wall, others = bake_ours(level, out, args.config, sets, args.jobs, args.reuse)
            stage = report["stages"]["lightmap_ao" if kind == "lightmap" else "vertex_ao"]
            phases: dict[str, float] = {}
            for obj in stage["objects"]:
                for k, v in obj.get("phase_seconds", {}).items():
                    phases[k] = phases.get(k, 0.0) + v
            if kind == "lightmap":
                pages = read_pages(out)
                values = {k: page for k, (page, _) in pages.items()}
                if first_out is None:
                    domain = valid_texels(out, level, args.config, sets, pages)
            else:
                keys, ao = receivers(out / "level.glb")
                values = {0: ao}
                if first_out is None:
                    domain = {0: keys}
            first_out = first_out or out
            runs.append(Run("ours", samples, seed, stage["totals"]["seconds"], wall, values, phases, others))
            print(f"  ours {tag} samples={samples} seed={seed}: stage {runs[-1].seconds:.2f} s, "
                  f"process {wall:.2f} s", flush=True)
    return runs, first_out / "level.glb", domain


# --- Blender's side --------------------------------------------------------------------------------


def blender_runs(kind: str, level_glb: Path, work: Path, args, pages: dict[int, tuple[int, int]]) -> tuple[
        list[Run], dict]:
    """Cycles bakes of our level.glb at every (samples, seed), in one Blender process; (runs, summary)."""
    out = work / f"blender_{kind}"
    cmd = [str(args.blender_python), str(CYCLES_SCRIPT), kind, str(level_glb), str(out),
           "--samples", *map(str, args.blender_samples), "--seeds", *map(str, args.seeds),
           "--distance", str(args.distance), "--threads", str(args.jobs),
           "--pages", json.dumps({str(k): list(v) for k, v in pages.items()}),
           "--margin", str(getattr(args, "blender_margin", 0))]
    summary, wall, others = measured(cmd, None, out, lambda _: json.loads((out / "blender.json").read_text()),
                                     args.reuse)
    runs = []
    for r in summary["runs"]:
        name = f"s{r['samples']}_seed{r['seed']}"
        if kind == "lightmap":
            values = {k: np.load(out / f"page_{k}_{name}.npy").astype(np.float64) for k in pages}
        else:
            values = {0: np.load(out / f"vertex_{name}.npy")}
        # The process wall is shared by all bakes of the process: its share in proportion to bake time.
        share = r["seconds"] / sum(x["seconds"] for x in summary["runs"])
        runs.append(Run("blender", r["samples"], r["seed"], r["seconds"], wall * share, values, others=others))
        print(f"  blender {kind} samples={r['samples']} seed={r['seed']}: bake {r['seconds']:.2f} s", flush=True)
    summary["process_wall"] = wall
    return runs, summary


def match_vertices(ours: np.ndarray, table: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Blender's vertex rows (position, normal, AO) matched to our receiver keys: (our receiver index,
    Blender row) for the first Blender vertex of each receiver that has one within MATCH_TOLERANCE."""
    keys = np.column_stack([table[:, :3], NORMAL_WEIGHT * table[:, 3:6]])
    dist, idx = cKDTree(ours).query(keys, distance_upper_bound=MATCH_TOLERANCE)
    hit = np.isfinite(dist)
    receiver, first = np.unique(idx[hit], return_index=True)
    return receiver, np.flatnonzero(hit)[first]


# --- comparing -------------------------------------------------------------------------------------


def flat(run: Run, mask: dict[int, np.ndarray]) -> np.ndarray:
    """A run's values at the compared positions, concatenated over pages."""
    return np.concatenate([run.values[k][mask[k]] for k in sorted(mask)])


def by_samples(runs: list[Run], values: dict[int, np.ndarray]) -> dict[int, list[tuple[Run, np.ndarray]]]:
    """Runs grouped by sample count (ascending), each with its compared values, in seed order."""
    groups: dict[int, list[tuple[Run, np.ndarray]]] = {}
    for r in runs:
        groups.setdefault(r.samples, []).append((r, values[id(r)]))
    return dict(sorted(groups.items()))


def seed_difference(pair: list[tuple[Run, np.ndarray]]) -> np.ndarray:
    """(seed a - seed b) / sqrt(2) per value: an estimate's own noise, sampled."""
    (_, a), (_, b) = pair[:2]
    return (a - b) / math.sqrt(2)


def clipped(d: np.ndarray, keep: np.ndarray) -> tuple[float, np.ndarray]:
    """RMS of d over `keep`, iteratively leaving out |d| > CLIP x RMS (sigma clipping); (RMS, the values
    left out). Ray noise has light tails, so that leaves out almost nothing of it; values that flip with
    the seed (an inside-geometry decision, a fit's surface points) are far out, and would set the RMS."""
    out = np.zeros(d.shape, bool)
    for _ in range(50):
        rms = float(np.sqrt(np.mean(d[keep & ~out] ** 2)))
        new = np.abs(d) > CLIP * rms
        if np.array_equal(new, out):
            break
        out = new
    return rms, out & keep


@dataclass
class Side:
    """One side's measurements per sample count (clipped noise, noise over all values, the clipped share)
    and its fits."""

    samples: np.ndarray
    noise: np.ndarray
    noise_all: np.ndarray
    clipped: np.ndarray
    seconds: np.ndarray
    wall: np.ndarray
    others: np.ndarray

    def slope(self) -> float:
        """Fitted exponent k of noise ~ N^k (-0.5 for plain Monte Carlo)."""
        return float(np.polyfit(np.log(self.samples), np.log(self.noise), 1)[0])

    def samples_at(self, target: float) -> float:
        """Samples for noise `target` by the power law through the measured noise (log-log fit)."""
        k, a = np.polyfit(np.log(self.samples), np.log(self.noise), 1)
        return float(math.exp((math.log(target) - a) / k))

    def time_at(self, samples: float, wall: bool = False) -> float:
        """Seconds at `samples` by the line through the measured (samples, seconds)."""
        t1, t0 = np.polyfit(self.samples, self.wall if wall else self.seconds, 1)
        return float(t0 + t1 * samples)

    def extrapolated(self, target: float) -> bool:
        """Whether noise `target` lies outside the measured range."""
        return not self.noise.min() * 0.999 <= target <= self.noise.max() * 1.001

    def at(self, target: float) -> dict:
        """Everything measured and fitted, and the samples and times at noise `target`."""
        n = self.samples_at(target)
        return {"samples": self.samples.tolist(), "noise": self.noise.tolist(), "noise_all": self.noise_all.tolist(),
                "clipped": self.clipped.tolist(),
                "seconds": self.seconds.tolist(), "wall": self.wall.tolist(), "others": self.others.tolist(),
                "slope": self.slope(), "samples_at_target": n, "seconds_at_target": self.time_at(n),
                "wall_at_target": self.time_at(n, wall=True), "extrapolated": self.extrapolated(target)}


def side(groups: dict[int, list[tuple[Run, np.ndarray]]], keep: np.ndarray) -> tuple[Side, np.ndarray]:
    """A side's noise (clipped, over `keep`; and over all values), seed-averaged times and the others'
    largest CPU share per sample count; and the values clipped at its largest sample count."""
    g = list(groups.values())
    noises = [clipped(seed_difference(x), keep) for x in g]
    every = [float(np.sqrt(np.mean(seed_difference(x) ** 2))) for x in g]
    return Side(np.array(list(groups), float), np.array([n for n, _ in noises]), np.array(every),
                np.array([out.sum() / keep.sum() for _, out in noises]),
                np.array([np.mean([r.seconds for r, _ in x]) for x in g]),
                np.array([np.mean([r.wall for r, _ in x]) for x in g]),
                np.array([max(r.others for r, _ in x) for x in g])), noises[-1][1]


def agreement(ours: np.ndarray, blender: np.ndarray, keep: np.ndarray, noise_ours: float,
              noise_blender: float) -> dict:
    """Blender minus ours (each the mean of its two seeds): mean over all values and over the kept ones,
    and the kept ones' RMS with both sides' remaining noise taken out (a mean of two has noise^2 / 2)."""
    d = blender - ours
    excess = np.mean(d[keep] ** 2) - (noise_ours ** 2 + noise_blender ** 2) / 2
    return {"values": int(d.size), "mean": float(d.mean()), "ours_mean": float(ours.mean()),
            "blender_mean": float(blender.mean()), "disagree": float(np.mean(np.abs(d) > OUTLIER)),
            "kept": float(keep.mean()), "mean_kept": float(d[keep].mean()),
            "rms_kept": float(math.sqrt(max(excess, 0.0)))}


def compare(label: str, ours_runs: list[Run], blender_runs: list[Run], ours_vals: dict, bl_vals: dict,
            target_noise: float | None, subset: np.ndarray | None = None) -> dict:
    """Noise, equal-noise times and agreement of one (level, kind, method) from compared value arrays.

    Each side's noise is its clipped RMS (`clipped`) over the values where the two sides' best estimates
    agree within OUTLIER (elsewhere they treat the geometry differently); the clipped shares and the
    noise over all values are reported too. Agreement is over the values neither side clipped at its
    largest sample count. `subset`: a further mask for the agreement figures alone (`interior`)."""
    go, gb = by_samples(ours_runs, ours_vals), by_samples(blender_runs, bl_vals)
    best_o = np.mean([v for _, v in go[max(go)]], axis=0)
    best_b = np.mean([v for _, v in gb[max(gb)]], axis=0)
    agree = np.abs(best_b - best_o) <= OUTLIER
    (so, clip_o), (sb, clip_b) = side(go, agree), side(gb, agree)
    keep = agree & ~clip_o & ~clip_b
    target = target_noise or float(sb.noise[-1])
    ours, blender = so.at(target), sb.at(target)
    # A side whose noise hardly falls with samples (a floor) reaches the target, if ever, far beyond what
    # was measured: no time is given for it.
    reached = all(x["samples_at_target"] <= REACH * max(x["samples"]) for x in (ours, blender))
    result = {"label": label, "target_noise": target, "ours": ours, "blender": blender, "reached": reached,
              "ratio": blender["seconds_at_target"] / ours["seconds_at_target"] if reached else None,
              "ratio_wall": blender["wall_at_target"] / ours["wall_at_target"] if reached else None,
              "agreement": agreement(best_o, best_b, keep, float(so.noise[-1]), float(sb.noise[-1]))}
    if subset is not None:
        result["agreement_interior"] = agreement(best_o[subset], best_b[subset], keep[subset],
                                                 float(so.noise[-1]), float(sb.noise[-1]))
    return result


def compare_lightmaps(ours: list[Run], blender: list[Run], domain: dict, label: str, target) -> dict:
    """Lightmaps: the texels both baked (ours valid, Blender's >= 0 in its first run). Agreement is also
    given over the interior texels (all 8 neighbours compared too): at a chart's border the two
    footprints differ (ours: the texel square clipped to the triangles, rays starting inside geometry left
    out; Cycles: its pixel-centre sample jittered and mirrored back into that one triangle)."""
    mask = {k: domain[k] & (blender[0].values[k] >= 0) for k in domain}
    interior = {k: ndimage.binary_erosion(m, np.ones((3, 3), bool)) for k, m in mask.items()}
    subset = np.concatenate([interior[k][mask[k]] for k in sorted(mask)])
    ov = {id(r): flat(r, mask) for r in ours}
    bv = {id(r): flat(r, mask) for r in blender}
    result = compare(label, ours, blender, ov, bv, target, subset)
    ours_texels, both = sum(int(m.sum()) for m in domain.values()), sum(int(m.sum()) for m in mask.values())
    result["compared"] = f"{both:,} of {ours_texels:,} texels"
    # Cycles bakes only texels whose centre lies in a triangle; where triangles are smaller than texels it
    # skips many that we bake. Its per-sample cost scaled to our texel count (the fixed part kept):
    b = result["blender"]
    t1, t0 = np.polyfit(b["samples"], b["seconds"], 1)
    scaled = t0 + t1 * b["samples_at_target"] * ours_texels / both
    result["blender_texel_scaled_seconds"] = float(scaled)
    result["ratio_texel_scaled"] = float(scaled / result["ours"]["seconds_at_target"])
    return result


def compare_vertices(ours: list[Run], blender: list[Run], keys: np.ndarray, label: str, target) -> dict:
    """Vertex AO: our receivers that a Blender vertex matches."""
    receiver, row = match_vertices(keys, blender[0].values[0])
    ov = {id(r): r.values[0][receiver] for r in ours}
    bv = {id(r): r.values[0][row, 6] for r in blender}
    result = compare(label, ours, blender, ov, bv, target)
    result["compared"] = f"{len(receiver):,} of {len(keys):,} receivers"
    return result


# --- the tables ------------------------------------------------------------------------------------


def print_agreement(name: str, a: dict) -> None:
    """One line of Blender minus ours."""
    print(f"  {name}: Blender - ours mean {a['mean']:+.4f} over {a['values']:,} (ours {a['ours_mean']:.4f}, "
          f"Blender {a['blender_mean']:.4f}); |d| > {OUTLIER}: {100 * a['disagree']:.2f}%; kept "
          f"{100 * a['kept']:.1f}%: mean {a['mean_kept']:+.4f}, rms {a['rms_kept']:.4f} (noise removed)")


def print_result(r: dict) -> None:
    """One comparison: both sides' noise and time per sample count, the equal-noise line, agreement."""
    print(f"\n{r['label']}: {r['compared']}, target noise {r['target_noise']:.4f}")
    print(f"  {'side':8} {'samples':>8} {'noise':>8} {'clipped':>8} {'all':>8} {'bake s':>8} {'process s':>10} "
          f"{'others':>7}")
    for name in ("ours", "blender"):
        s = r[name]
        for n, e, c, q, t, w, o in zip(s["samples"], s["noise"], s["clipped"], s["noise_all"], s["seconds"],
                                       s["wall"], s["others"]):
            print(f"  {name:8} {n:8.0f} {e:8.4f} {100 * c:7.2f}% {q:8.4f} {t:8.2f} {w:10.2f} {100 * o:6.0f}%")
    print(f"  {'side':8} {'N@target':>8} {'slope':>8} {'bake s':>8} {'process s':>10}")
    for name in ("ours", "blender"):
        s = r[name]
        star = "*" if s["extrapolated"] else " "
        if s["samples_at_target"] > REACH * max(s["samples"]):
            print(f"  {name:8} {'> ' + str(REACH * max(s['samples'])):>8} {s['slope']:8.2f} (the noise hardly falls: "
                  f"not reached)")
        else:
            print(f"  {name:8} {s['samples_at_target']:8.0f} {s['slope']:8.2f} {s['seconds_at_target']:8.2f}{star}"
                  f" {s['wall_at_target']:10.2f}")
    if r["reached"]:
        print(f"  ratio Blender / ours at equal noise: {r['ratio']:.2f}x (bake), {r['ratio_wall']:.2f}x (process)")
    else:
        print("  ratio Blender / ours at equal noise: none (a side does not reach the target noise)")
    if "ratio_texel_scaled" in r and r["reached"]:
        print(f"  Blender's per-sample time scaled to all our texels ({r['compared']} compared): "
              f"{r['blender_texel_scaled_seconds']:.2f} s -> {r['ratio_texel_scaled']:.2f}x")
    print_agreement("all", r["agreement"])
    if "agreement_interior" in r:
        print_agreement("interior texels", r["agreement_interior"])


def print_phases(label: str, runs: list[Run]) -> None:
    """Our lightmap stage's seconds per phase at each sample count (seed-averaged)."""
    groups: dict[int, list[Run]] = {}
    for r in runs:
        groups.setdefault(r.samples, []).append(r)
    names = sorted({k for r in runs for k in r.phases})
    print(f"\n{label}: our phases, seconds (seed-averaged; summed over objects)")
    print("  " + f"{'samples':>8} " + " ".join(f"{n:>8}" for n in names) + f" {'stage':>8}")
    for n, g in sorted(groups.items()):
        print(f"  {n:8d} " + " ".join(f"{np.mean([r.phases.get(k, 0) for r in g]):8.2f}" for k in names)
              + f" {np.mean([r.seconds for r in g]):8.2f}")


# --- main ------------------------------------------------------------------------------------------


def run_level(level: Path, args) -> list[dict]:
    """Every requested comparison on one level."""
    work = args.work / level.stem
    work.mkdir(parents=True, exist_ok=True)
    known = set(STAGES)
    struct = structural_copy(level, config.load(args.config, known), work / f"{level.stem}_structural.glb")
    print(f"{level}: structural copy {struct}", flush=True)
    results = []
    if "lightmap" in args.kinds:
        ours, glb, domain = our_runs("lightmap", None, struct, work, args)
        sizes = {k: (m.shape[1], m.shape[0]) for k, m in domain.items()}
        blender, summary = blender_runs("lightmap", glb, work, args, sizes)
        r = compare_lightmaps(ours, blender, domain, f"{level.stem} lightmap", args.target_noise)
        r["blender_import_seconds"] = summary["import_seconds"]
        print_result(r)
        print_phases(f"{level.stem} lightmap", ours)
        results.append(r)
    if "vertex" in args.kinds:
        blender = None
        for method in args.vertex_methods:
            ours, glb, domain = our_runs("vertex", method, struct, work, args)
            if blender is None:  # the same mesh for every method: Blender bakes it once
                blender, summary = blender_runs("vertex", glb, work, args, {})
            r = compare_vertices(ours, blender, domain[0], f"{level.stem} vertex ({method})", args.target_noise)
            r["blender_import_seconds"] = summary["import_seconds"]
            print_result(r)
            results.append(r)
    return results


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("levels", nargs="*", type=Path, default=[ROOT / "assets/market/market.glb"])
    ap.add_argument("-c", "--config", type=Path, default=ROOT / "pipeline.yaml")
    ap.add_argument("--work", type=Path, default=ROOT / "build/vs_blender")
    ap.add_argument("--blender-python", type=Path, default=Path("/tmp/bpyenv/bin/python"))
    ap.add_argument("--jobs", type=int, default=2, help="threads on both sides")
    ap.add_argument("--distance", type=float, default=2.0)
    ap.add_argument("--seeds", type=int, nargs=2, default=[1, 2])
    ap.add_argument("--our-samples", type=int, nargs="+", default=None, help="default 64 256 (quick: 32 128)")
    ap.add_argument("--blender-samples", type=int, nargs="+", default=None, help="default 16 64 (quick: 8 32)")
    ap.add_argument("--vertex-methods", nargs="+", default=None, choices=("least_squares", "point"),
                    help="default least_squares point (quick: least_squares)")
    ap.add_argument("--kinds", nargs="+", default=["lightmap", "vertex"], choices=("lightmap", "vertex"))
    ap.add_argument("--target-noise", type=float, default=None,
                    help="common noise (default: Blender's at its largest sample count)")
    ap.add_argument("--quick", action="store_true", help="fewer samples, one vertex method")
    ap.add_argument("--json", type=Path, default=None, help="also write every figure here")
    ap.add_argument("--reuse", action="store_true",
                    help="take the bakes an earlier run left in --work with the same commands (re-analysis)")
    args = ap.parse_args()
    args.our_samples = args.our_samples or ([32, 128] if args.quick else [64, 256])
    args.blender_samples = args.blender_samples or ([8, 32] if args.quick else [16, 64])
    args.vertex_methods = args.vertex_methods or (["least_squares"] if args.quick else ["least_squares", "point"])
    args.work, args.config = args.work.resolve(), args.config.resolve()
    args.work.mkdir(parents=True, exist_ok=True)
    if not args.reuse:
        warm_up(args.work, args)
    results = [r for level in args.levels for r in run_level(level.resolve(), args)]
    print("\nsummary: Blender bake time / our stage time at equal noise")
    for r in results:
        a = r["agreement"]
        where = f"  {r['label']:34} noise {r['target_noise']:.4f}: "
        if r["reached"]:
            where += (f"ours {r['ours']['seconds_at_target']:7.2f} s, Blender {r['blender']['seconds_at_target']:7.2f}"
                      f" s -> {r['ratio']:5.2f}x (process {r['ratio_wall']:5.2f}x")
            where += f", texels scaled {r['ratio_texel_scaled']:5.2f}x); " if "ratio_texel_scaled" in r else "); "
        else:
            where += "not reached by a side; "
        print(where + f"Blender - ours {a['mean']:+.4f}, kept {a['mean_kept']:+.4f}")
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
