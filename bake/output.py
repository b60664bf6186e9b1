"""Write a baked level directory: level.glb with `_AO` vertex attributes, and manifest.json."""
from __future__ import annotations

import copy

import numpy as np

from . import gltf
from .files import atomic_write, canonical_json, sha256_file
from .report import error_stats
from .settings import as_dict

#: Files of the baked directory that hold measurements (timings), not baked data: not hashed in the manifest.
MEASUREMENT_FILES = ("report.json", "report.html")


def level_glb(level, vertex_rows: list[tuple]) -> bytes:
    """The input level as one GLB, each baked primitive with a `_AO` attribute (FLOAT SCALAR in [0, 1]).

    vertex_rows: (vertex_ao.Task, vertex_ao.Result) pairs. Nodes of one mesh whose AO is the same task's
    share the mesh; a node whose AO differs (structural AO of an instanced mesh) gets its own mesh copy,
    and nodes that were not baked keep the original mesh.
    """
    writer = gltf.Writer(level.document)
    js = writer.json
    ao_of = {o.node: (t.name, r.ao) for t, r in vertex_rows for o in t.objects}
    by_mesh: dict[int, list] = {}
    for obj in level.objects:
        by_mesh.setdefault(obj.mesh, []).append(obj)
    for mesh, objs in sorted(by_mesh.items()):
        # Distinct tasks in first-seen order, unbaked nodes (None) first so they keep the original mesh.
        groups = sorted(dict.fromkeys(ao_of.get(o.node, (None,))[0] for o in objs), key=lambda g: g is not None)
        for gi, g in enumerate(groups):
            if g is None:
                continue
            members = [o for o in objs if ao_of.get(o.node, (None,))[0] == g]
            target = mesh
            if gi > 0:
                js["meshes"].append(copy.deepcopy(js["meshes"][mesh]))
                target = len(js["meshes"]) - 1
                js["meshes"][target]["name"] = f"{js['meshes'][mesh].get('name', 'mesh')}@{members[0].name}"
            ao = np.clip(ao_of[members[0].node][1], 0.0, 1.0).astype(np.float32)
            for prim in members[0].primitives:
                acc = writer.add_accessor(ao[prim.start:prim.start + prim.count])
                js["meshes"][target]["primitives"][prim.primitive]["attributes"]["_AO"] = acc
            for o in members:
                js["nodes"][o.node]["mesh"] = target
    return writer.glb()


def _stage_stats(rows: list[tuple]) -> dict:
    se = np.concatenate([r.se for _, r in rows]) if rows else np.zeros(0)
    return {"tasks": len(rows), "objects": sum(len(t.objects) for t, _ in rows),
            "receivers": int(sum(r.receivers for _, r in rows)), **error_stats(se)}


def write_manifest(plan, results: dict[str, list[tuple]], version: str, stage_versions: dict[str, str]) -> None:
    """manifest.json: inputs and hashes, settings, code version, every baked file and its hash, stats.

    Holds no timings, so equal inputs and settings give a byte-identical manifest.
    """
    out = plan.out
    files = {}
    for path in sorted(p for p in out.rglob("*") if p.is_file()):
        rel = path.relative_to(out).as_posix()
        if rel != "manifest.json" and rel not in MEASUREMENT_FILES and not path.name.startswith("."):
            files[rel] = sha256_file(path)
    manifest = {
        "code_version": version,
        "inputs": [{"name": plan.level.path.name, "path": str(plan.level.path.resolve()),
                    "sha256": plan.level.input_hash}],
        "settings": {"tags": plan.config.tags,
                     "stages": {sp.name: as_dict(sp.settings) for sp in plan.stages if not sp.skipped}},
        "stages": {sp.name: ({"skipped": sp.skipped} if sp.skipped else
                             {"code_version": stage_versions[sp.name], **_stage_stats(results[sp.name])})
                   for sp in plan.stages},
        "files": files,
    }
    atomic_write(out / "manifest.json", canonical_json(manifest))

