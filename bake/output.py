"""The baked level directory's shared files: level.glb (the input with every stage's part) and manifest.json."""
from __future__ import annotations

import copy

from .formats import gltf
from .files import BakeError, canonical_json, sha256_bytes
from .scene import Level
from .settings import as_dict
from .stage import GlbPart

#: Files of the baked directory that hold measurements (timings; `bake study`), not baked data: not hashed in
#: the manifest.
MEASUREMENT_FILES = ("report.json", "report.html", "study.json", "study.png")
#: Files the pipeline writes itself: no stage may write these paths.
SHARED_FILES = ("level.glb", "manifest.json") + MEASUREMENT_FILES


def level_glb(level: Level, parts: list[GlbPart]) -> bytes:
    """The input level as one GLB with every stage's part (`bake.stage.GlbPart`, in stage order): each
    baked node's primitives get the stages' vertex attributes, or are rewritten by the stage that rebuilds
    them (lightmaps).

    Nodes of one mesh whose baked data come from the same tasks share the mesh; a node whose data differ
    (structural AO of an instanced mesh) gets its own mesh copy, and nodes that were not baked keep the
    original mesh.
    """
    writer = gltf.Writer(level.document)
    js = writer.json
    rewriters = [(p, p.rewriter(writer)) for p in parts if p.rewriter]
    by_mesh: dict[int, list] = {}
    for obj in level.objects:
        by_mesh.setdefault(obj.mesh, []).append(obj)
    for mesh, objs in sorted(by_mesh.items()):
        original = copy.deepcopy(js["meshes"][mesh])

        def group_of(o):
            return tuple(p.edits[o.node].group if o.node in p.edits else None for p in parts)

        # Distinct groups in first-seen order, unbaked nodes first so they keep the original mesh.
        groups = sorted(dict.fromkeys(group_of(o) for o in objs), key=lambda g: any(x is not None for x in g))
        for gi, g in enumerate(groups):
            if all(x is None for x in g):
                continue
            members = [o for o in objs if group_of(o) == g]
            target = mesh
            if gi > 0:
                js["meshes"].append(copy.deepcopy(original))
                target = len(js["meshes"]) - 1
                js["meshes"][target]["name"] = f"{original.get('name', 'mesh')}@{members[0].name}"
            first = members[0]
            attributes = {name: a for p in parts if first.node in p.edits
                          for name, a in p.edits[first.node].attributes.items()}
            rewrite = [rw for p, rw in rewriters if first.node in p.edits]
            if len(rewrite) > 1:
                raise BakeError(f"{first.name}: two stages rebuild its primitives")
            prims = [[p] for p in js["meshes"][target]["primitives"]]
            for prim in first.primitives:
                out = prims[prim.primitive][0]
                extra = {name: a[prim.start:prim.start + prim.count] for name, a in attributes.items()}
                if rewrite:
                    prims[prim.primitive] = rewrite[0](level.document, out, first, prim, extra)
                else:
                    out["attributes"].update({name: writer.add_accessor(a) for name, a in extra.items()})
            js["meshes"][target]["primitives"] = [p for ps in prims for p in ps]
            for o in members:
                js["nodes"][o.node]["mesh"] = target
    if rewriters:
        writer.prune()  # the rebuilt primitives' old vertex data
    return writer.glb()


def manifest(plan, results: dict[str, list[tuple]], files: dict[str, bytes], version: str,
             stages: dict[str, dict]) -> bytes:
    """manifest.json: inputs and hashes, settings, code version, every file this run wrote (`files`, path
    relative to OUT -> bytes; the reports, which hold timings, left out) with its hash, and per stage the
    entry `stages` gives, or why it was skipped.

    Holds no timings, so equal inputs and settings give a byte-identical manifest. Files in OUT that this
    run did not write (an engine's .meta files, the cache) are not baked outputs and are not listed.
    """
    return canonical_json({
        "code_version": version,
        "inputs": [{"name": plan.level.path.name, "path": str(plan.level.path.resolve()),
                    "sha256": plan.level.input_hash}],
        "settings": {"tags": plan.config.tags,
                     "stages": {sp.name: as_dict(sp.settings) for sp in plan.stages if sp.name in results}},
        # A stage left out by --only whose cached results were complete is recorded as the full bake did.
        "stages": {sp.name: stages[sp.name] if sp.name in results else {"skipped": sp.skipped}
                   for sp in plan.stages},
        "files": {path: sha256_bytes(data) for path, data in sorted(files.items()) if path not in MEASUREMENT_FILES},
    })
