"""Hostile input, the long run: seeded mutations of small levels of this repository (.glb bytes, .gltf text
and JSON structure, .obj, pipeline.yaml), each baked into an OUT that held a good bake; prints the table of
findings (the short run is tests/test_fuzz.py).

A finding is: a traceback or the internal-error guard (exit 3), an error of more than one line, a hang
(no exit within --timeout), a damaged output (a failed bake changed a file of OUT; results it cached
before failing may be added), temporary files left in OUT, a
level.glb the Khronos validator rejects after exit 0, or a Khronos-invalid input accepted with no warning.
Each bake runs in a process forked from this one (the modules imported once), one thread, memory capped.
Usage: python benchmarks/fuzz.py [--count 2200] [--seed 0] [--work build/fuzz] [--jobs 2] [--keep]
"""
from __future__ import annotations

import argparse
import collections
import copy
import hashlib
import json
import os
import random
import resource
import shutil
import signal
import struct
import sys
import time
from pathlib import Path

import numpy as np
import trimesh
import yaml

from bake.formats import gltf
from bake.formats.gltf_validator import validate_many
from bake.scene import add_mesh, load_level

# The short run's helpers (tests/conftest.py): one JSON path walker for both runs.
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from conftest import json_paths  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
KINDS = ("glb_bytes", "glb_json", "gltf_text", "gltf_json", "obj", "pipeline")
#: Memory cap per bake (address space): a mutation asking for more must fail with one line, not take the machine.
MEMORY_CAP = 3 << 30


def _box(lo, hi):
    b = trimesh.creation.box(bounds=np.array([lo, hi], float))
    return b.vertices, b.faces


def seed_writer() -> gltf.Writer:
    """The fuzzed level: a market excerpt (its smallest structural objects and four props, world space)
    plus a character box and a prop with texture coordinates, so every stage has work."""
    market = load_level(REPO / "assets" / "market" / "market.glb")
    structural = sorted((o for o in market.objects if "structural" in o.tags), key=lambda o: len(o.faces))[:2]
    props = [o for o in market.objects if "structural" not in o.tags and not o.skinned][:4]
    w = gltf.Writer()
    for o in structural + props:
        add_mesh(w, o.name, o.vertices, o.faces, o.normals, {"bake": {"tags": sorted(o.tags - {"rigid"})}})
    v, f = _box((-0.2, 0.0, -0.15), (0.2, 1.8, 0.15))
    add_mesh(w, "hero", v + [2.0, 0.0, 2.0], f, extras={"bake": {"tags": ["character"]}})
    v, f = _box((-0.3, 0.0, -0.3), (0.3, 0.6, 0.3))
    uv = np.c_[v[:, 0], v[:, 2]].astype(np.float32) + 0.5
    add_mesh(w, "crate_uv", v + [-2.0, 0.0, -2.0], f,
             attributes={"TEXCOORD_0": w.add_accessor(uv), "TEXCOORD_1": w.add_accessor(uv)})
    return w


def gltf_text(w: gltf.Writer, bin_name: str) -> tuple[bytes, bytes]:
    """The writer's document as .gltf JSON text and its external .bin."""
    body = b"".join(w.chunks)
    body += b"\0" * (-len(body) % 4)
    js = copy.deepcopy(w.json)
    js["buffers"] = [{"uri": bin_name, "byteLength": len(body)}]
    return json.dumps(js, indent=1).encode(), body


def obj_text(w: gltf.Writer) -> bytes:
    """The level as one Wavefront OBJ (positions and faces of every node, one `o` per object)."""
    level = load_level(_write(Path(os.environ.get("TMPDIR", "/tmp")) / "fuzz_seed.glb", w.glb()))
    lines, base = [], 1
    for o in level.objects:
        lines.append(f"o {o.name}")
        lines += [f"v {x:.6g} {y:.6g} {z:.6g}" for x, y, z in o.vertices]
        lines += [f"f {a + base} {b + base} {c + base}" for a, b, c in o.faces]
        base += len(o.vertices)
    return ("\n".join(lines) + "\n").encode()


def pipeline_text() -> bytes:
    """The repository's pipeline.yaml at 16 samples and coarse lightmaps and fields (a bake in about a second)."""
    cfg = yaml.safe_load((REPO / "pipeline.yaml").read_text())
    st = cfg["stages"]
    for name in ("vertex_ao", "lightmap_ao", "ao_fields"):
        st[name]["samples"], st[name]["max_samples"] = 16, 64
    st["lightmap_ao"]["texels_per_unit"], st["ao_fields"]["max_resolution"] = 2.0, 12
    st["vertex_ao"]["check_points"] = 256
    st["character_ao"]["check_samples"] = 32
    return yaml.safe_dump(cfg, sort_keys=False).encode()


def _write(path: Path, data: bytes) -> Path:
    path.write_bytes(data)
    return path


# ---- mutations -------------------------------------------------------------------------------------------

def _odd_value(rng: random.Random, old):
    choices = [None, True, -1, 0, 1, 2, 3, 7, 255, 65535, 2 ** 31, 2 ** 32 + 1, 2 ** 63, -2 ** 40, 1.5, -0.0,
               1e39, 1e308, "", "x", "5", "../../etc/passwd", "data:application/octet-stream;base64,AAAA",
               "CON", "a" * 300, [], [1], [None], {}, {"a": 1}, [0.0] * 16, [1e30, 0, 0, 0],
               [0, 0, 0, 0], [float(rng.randint(-5, 5)) for _ in range(3)]]
    if isinstance(old, (int, float)) and not isinstance(old, bool):
        choices += [old + 1, old - 1, old * 2, -old, old + 1000, old // 2 if isinstance(old, int) else old / 3]
    if isinstance(old, list) and old:
        choices += [old[:-1], old + old[:1], list(reversed(old))]
    return copy.deepcopy(rng.choice(choices))


def mutate_json(js: dict, rng: random.Random) -> dict:
    """1-3 structural edits: delete, retype, duplicate, swap, out-of-range, or a targeted edit (min/max,
    skins, matrices, extensions, counts, byteLength, deep nesting)."""
    js = copy.deepcopy(js)
    for _ in range(rng.randint(1, 3)):
        paths = [p for p in json_paths(js) if p]
        op = rng.random()
        if op < 0.2 and paths:
            path = rng.choice(paths)
            parent = _get(js, path[:-1])
            if isinstance(parent, dict):
                parent.pop(path[-1], None)
            elif isinstance(parent, list) and path[-1] < len(parent):
                parent.pop(path[-1])
        elif op < 0.55 and paths:
            path = rng.choice(paths)
            _get(js, path[:-1])[path[-1]] = _odd_value(rng, _get(js, path))
        elif op < 0.65:
            arr = rng.choice([k for k in ("accessors", "bufferViews", "nodes", "meshes") if js.get(k)] or ["nodes"])
            if js.get(arr):
                js[arr].append(copy.deepcopy(rng.choice(js[arr])))
        else:
            _targeted(js, rng)
    return js


#: Placeholder of a deeply nested array in mutated JSON (`dumps`).
DEEP = "__deep__"


def dumps(js: dict) -> bytes:
    """JSON text of a mutated document, its DEEP placeholders expanded into nested arrays."""
    text = json.dumps(js)
    while DEEP in text:
        i = text.index('"' + DEEP)
        j = text.index('"', i + 1)
        n = int(text[i + 1 + len(DEEP):j])
        text = text[:i] + "[" * n + "]" * n + text[j + 1:]
    return text.encode()


def _get(js, path):
    for k in path:
        js = js[k]
    return js


def _targeted(js: dict, rng: random.Random) -> None:
    accs, nodes = js.get("accessors", []), js.get("nodes", [])
    what = rng.randrange(9)
    if what == 0 and accs:
        a = rng.choice(accs)
        n = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}.get(a.get("type"), 1)
        a["min"], a["max"] = [rng.uniform(-1, 1)] * n, [rng.uniform(-1, 1)] * n
    elif what == 1 and nodes:
        rng.choice(nodes)["skin"] = 0
        js.setdefault("skins", [{"joints": [0]}])
    elif what == 2 and nodes:
        rng.choice(nodes)["matrix"] = [rng.uniform(-2, 2) for _ in range(16)]
    elif what == 3:
        js.setdefault("extensionsRequired", []).append(rng.choice(["KHR_draco_mesh_compression", "EXT_unknown"]))
        js.setdefault("extensionsUsed", []).append("EXT_unknown")
    elif what == 4 and accs:
        rng.choice(accs)["count"] = rng.choice([0, 1, 2 ** 28, 2 ** 31, 3])
    elif what == 5 and js.get("buffers"):
        js["buffers"][0]["byteLength"] = rng.choice([1, 4, 2 ** 33, js["buffers"][0].get("byteLength", 4) + 8])
    elif what == 6:  # a placeholder `dumps` turns into arrays nested that deep (json.dumps itself cannot)
        js.setdefault("extras", {})["deep"] = f"{DEEP}{rng.choice([50, 3000])}"
    elif what == 7 and nodes:
        rng.choice(nodes).update(rng.choice([{"mesh": len(js.get("meshes", []))}, {"children": [len(nodes)]},
                                             {"children": [0]}, {"camera": 0}, {"weights": [1.0]}]))
    elif what == 8 and js.get("meshes"):
        prim = rng.choice(rng.choice(js["meshes"]).get("primitives", [{}]) or [{}])
        prim.update(rng.choice([{"mode": rng.choice([0, 1, 5, 6, 9])}, {"material": 3}, {"targets": [{}]},
                                {"indices": len(accs)}, {"attributes": {"POSITION": 0, "TEXCOORD_0": 10 ** 6}}]))


def mutate_bytes(data: bytes, rng: random.Random) -> bytes:
    """Flip, insert, delete or truncate bytes, or rewrite a GLB chunk length (unaligned, too big) or
    duplicate a chunk."""
    b = bytearray(data)
    op = rng.randrange(6)
    if op == 0:
        for _ in range(rng.randint(1, 8)):
            b[rng.randrange(len(b))] = rng.randrange(256)
    elif op == 1:
        del b[rng.randrange(len(b)):]
    elif op == 2:
        i = rng.randrange(len(b))
        b[i:i] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 16)))
    elif op == 3 and b[:4] == b"glTF":
        struct.pack_into("<I", b, 12, rng.choice([struct.unpack_from("<I", b, 12)[0] + rng.choice([1, 2, 3, 8]),
                                                   2 ** 31, 0]))
    elif op == 4 and b[:4] == b"glTF":
        jlen = struct.unpack_from("<I", b, 12)[0]
        b += b[20 + jlen:]  # the BIN chunk twice
        struct.pack_into("<I", b, 8, len(b))
    else:
        i = rng.randrange(len(b))
        del b[i:i + rng.randint(1, 64)]
    return bytes(b)


def glb_with_json(glb: bytes, js: dict) -> bytes:
    """`glb` with its JSON chunk replaced by `js` (lengths rewritten)."""
    jlen = struct.unpack_from("<I", glb, 12)[0]
    text = dumps(js)
    text += b" " * (-len(text) % 4)
    out = bytearray(glb[:12]) + struct.pack("<II", len(text), 0x4E4F534A) + text + glb[20 + jlen:]
    struct.pack_into("<I", out, 8, len(out))
    return bytes(out)


def mutate_obj(text: bytes, rng: random.Random) -> bytes:
    lines = text.decode().splitlines()
    for _ in range(rng.randint(1, 4)):
        i = rng.randrange(len(lines))
        parts = lines[i].split()
        op = rng.randrange(5)
        if op == 0 and len(parts) > 1:
            parts[rng.randrange(1, len(parts))] = rng.choice(["1e39", "nan", "inf", "-0", "0", "-1", "999999",
                                                               "x", "1/2/3", "2147483648", ""])
            lines[i] = " ".join(parts)
        elif op == 1:
            del lines[i]
        elif op == 2:
            lines.insert(i, rng.choice(["f 1 2", "f 1 1 1", "v 1 2", "usemtl", "o", "g a b", "vn 0 0 0", "f -1 -2 -3",
                                        "s off", "\x00\x01", "f " + " ".join(["1"] * 40)]))
        elif op == 3:
            lines.insert(i, lines[rng.randrange(len(lines))])
        else:
            lines[i] = lines[i][:rng.randrange(len(lines[i]) + 1)]
    return ("\n".join(lines) + "\n").encode()


def mutate_yaml(text: bytes, rng: random.Random) -> bytes:
    if rng.random() < 0.25:
        return mutate_bytes(text, rng)
    cfg = yaml.safe_load(text)
    for _ in range(rng.randint(1, 3)):
        path = rng.choice([p for p in json_paths(cfg) if p])
        parent = _get(cfg, path[:-1])
        if rng.random() < 0.15 and isinstance(parent, dict):
            parent["unknown_key"] = 1
        else:
            try:
                parent[path[-1]] = _odd_value(rng, _get(cfg, path))
            except (KeyError, IndexError, TypeError):
                pass
    out = yaml.safe_dump(cfg, sort_keys=False).encode()
    if rng.random() < 0.05:
        out = b"a: " + b"[" * 1200 + b"]" * 1200 + b"\n"
    if rng.random() < 0.05:
        out += b"x: !!python/object/apply:os.system ['echo pwned']\n"
    return out


# ---- running ---------------------------------------------------------------------------------------------

def _tree(folder: Path) -> dict[str, str]:
    return {p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def start(case: Path, args: list[str]) -> int:
    """Fork a child that runs `bake ARGS` in-process (stdout, stderr into case/), memory capped."""
    pid = os.fork()
    if pid:
        return pid
    code = 4
    try:
        out, err = os.open(case / "stdout", os.O_WRONLY | os.O_CREAT), os.open(case / "stderr", os.O_WRONLY | os.O_CREAT)
        os.dup2(out, 1)
        os.dup2(err, 2)
        resource.setrlimit(resource.RLIMIT_AS, (MEMORY_CAP, MEMORY_CAP))
        from bake.cli import main
        try:
            main(args, prog_name="bake")
        except SystemExit as e:
            code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    except BaseException:
        import traceback
        traceback.print_exc()
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)


def judge(case: Path, code: int | None, good: dict[str, str], stderr: str) -> tuple[str, str]:
    """(class, detail) of one run."""
    errors = [ln for ln in stderr.splitlines() if ln.strip() and not ln.startswith("warning: ")]
    temps = [p.name for p in (case / "out").rglob(".*.tmp")]
    if code is None:
        return "hang", ""
    if "Traceback" in stderr or code not in (0, 2):
        return "traceback", (errors[-1] if errors else f"exit {code}")[:160]
    if temps:
        return "temp files left in OUT", temps[0]
    if code == 2:
        if len(errors) != 1 or not errors[0].startswith("error: "):
            return "error not one line", " | ".join(errors[:3])[:160]
        now = _tree(case / "out")
        # Results the bake cached before it failed are kept (working state, valid); nothing else may change.
        if any(now.get(k) != v for k, v in good.items()) or any(k not in good and not k.startswith("cache/") for k in now):
            return "damaged output", errors[0][:160]
        return "refused (one line, exit 2)", errors[0][:160]
    return "baked (exit 0)", ""


def make_case(kind: str, rng: random.Random, seeds: dict, case: Path) -> tuple[Path, Path]:
    """Write one mutated input into `case`; returns (level, pipeline)."""
    level, pipe = case / "level.glb", case / "pipeline.yaml"
    pipe.write_bytes(seeds["pipeline"])
    if kind == "glb_bytes":
        level.write_bytes(mutate_bytes(seeds["glb"], rng))
    elif kind == "glb_json":
        level.write_bytes(glb_with_json(seeds["glb"], mutate_json(seeds["json"], rng)))
    elif kind in ("gltf_text", "gltf_json"):
        level = case / "level.gltf"
        (case / "level.bin").write_bytes(seeds["bin"])
        text = seeds["gltf"]
        level.write_bytes(mutate_bytes(text, rng) if kind == "gltf_text" else
                          dumps(mutate_json(json.loads(text), rng)))
    elif kind == "obj":
        level = case / "level.obj"
        level.write_bytes(mutate_obj(seeds["obj"], rng))
    else:
        level.write_bytes(seeds["glb"])
        pipe.write_bytes(mutate_yaml(seeds["pipeline"], rng))
    return level, pipe


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--count", type=int, default=2200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--work", type=Path, default=REPO / "build" / "fuzz")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--timeout", type=float, default=120.0)
    ap.add_argument("--keep", action="store_true", help="Keep every case folder (default: only findings).")
    args = ap.parse_args()
    work = args.work.resolve()
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    w = seed_writer()
    gltf_js, bin_data = gltf_text(w, "level.bin")
    seeds = {"glb": w.glb(), "json": json.loads(json.dumps(w.json)), "gltf": gltf_js, "bin": bin_data,
             "obj": obj_text(w), "pipeline": pipeline_text()}
    seeds["json"]["buffers"] = [{"byteLength": len(bin_data)}]
    good_dir = work / "good"
    good_dir.mkdir()
    level, pipe = _write(good_dir / "level.glb", seeds["glb"]), _write(good_dir / "pipeline.yaml", seeds["pipeline"])
    pid = start(good_dir, ["level", str(level), "-o", str(good_dir / "out"), "-c", str(pipe), "--jobs", "1"])
    _, status = os.waitpid(pid, 0)
    assert os.waitstatus_to_exitcode(status) == 0, (good_dir / "stderr").read_text()
    good = _tree(good_dir / "out")
    # Warm the children's imports (numba caches, scipy) once in this process before forking.
    from bake.cli import main as _cli  # noqa: F401
    from bake import registry  # noqa: F401

    rng = random.Random(args.seed)
    todo = [(i, KINDS[i % len(KINDS)], random.Random(rng.getrandbits(64))) for i in range(args.count)]
    running: dict[int, tuple] = {}
    results = []
    t0 = time.perf_counter()
    while todo or running:
        while todo and len(running) < args.jobs:
            i, kind, r = todo.pop(0)
            case = work / f"case_{i:05d}_{kind}"
            case.mkdir()
            shutil.copytree(good_dir / "out", case / "out")
            for _ in range(20):  # a mutation the mutator itself cannot apply (it edited a type away): redraw
                try:
                    level, pipe = make_case(kind, r, seeds, case)
                    break
                except (TypeError, KeyError, IndexError, AttributeError, ValueError):
                    continue
            args_ = ["level", str(level), "-o", str(case / "out"), "-c", str(pipe), "--jobs", "1"]
            running[start(case, args_)] = (i, kind, case, time.perf_counter(), level)
        done = None
        while done is None:
            for pid, (i, kind, case, began, level) in list(running.items()):
                got, status = os.waitpid(pid, os.WNOHANG)
                if got:
                    done = pid, os.waitstatus_to_exitcode(status)
                    break
                if time.perf_counter() - began > args.timeout:
                    os.kill(pid, signal.SIGKILL)
                    os.waitpid(pid, 0)
                    done = pid, None
                    break
            else:
                time.sleep(0.01)
        pid, code = done
        i, kind, case, began, level = running.pop(pid)
        stderr = (case / "stderr").read_text(errors="replace")
        cls, detail = judge(case, code, good, stderr)
        results.append({"case": case.name, "kind": kind, "class": cls, "detail": detail, "level": str(level),
                        "warnings": stderr.count("warning: "), "seconds": time.perf_counter() - began})
        if len(results) % 100 == 0:
            print(f"  {len(results)} / {args.count} in {time.perf_counter() - t0:.0f} s", flush=True)
    # Outputs of exit 0 through the Khronos validator (one Node.js process), and the inputs they came from.
    baked = [r for r in results if r["class"] == "baked (exit 0)"]
    outs = validate_many([work / r["case"] / "out" / "level.glb" for r in baked])
    gl_inputs = [r for r in baked if r["level"].endswith((".glb", ".gltf"))]
    ins = validate_many([Path(r["level"]) for r in gl_inputs])
    for r, rep in zip(baked, outs):
        if rep["issues"]["numErrors"]:
            first = next(m for m in rep["issues"]["messages"] if m["severity"] == 0)
            r["class"], r["detail"] = "exit 0, level.glb invalid", f"{first['code']} {first['pointer'] if 'pointer' in first else ''}"
    for r, rep in zip(gl_inputs, ins):
        if rep["issues"]["numErrors"] and r["class"] == "baked (exit 0)":
            first = next(m for m in rep["issues"]["messages"] if m["severity"] == 0)
            r["class"] = "invalid input accepted, warned" if r["warnings"] else "invalid input accepted silently"
            r["detail"] = first["code"]
    findings = {"hang", "traceback", "temp files left in OUT", "error not one line", "damaged output",
                "exit 0, level.glb invalid", "invalid input accepted silently"}
    table = collections.Counter(r["class"] for r in results)
    kinds = collections.Counter(r["kind"] for r in results)
    print(f"{len(results)} mutations ({', '.join(f'{k} {kinds[k]}' for k in KINDS)}) in {time.perf_counter() - t0:.0f} s")
    print("| outcome | count | example |\n|---|---|---|")
    for cls in sorted(table, key=lambda c: (c not in findings, c)):
        ex = next(r for r in results if r["class"] == cls)
        print(f"| {cls}{' (finding)' if cls in findings else ''} | {table[cls]} | {ex['kind']}: {ex['detail']} |")
    detail = collections.Counter((r["class"], r["detail"].split(":")[0] if r["class"] in findings else "")
                                 for r in results if r["class"] in findings)
    for (cls, d), n in detail.most_common(30):
        print(f"  {n:5d}  {cls}: {d}")
    (work / "results.json").write_text(json.dumps(results, indent=1))
    if not args.keep:
        for r in results:
            if r["class"] not in findings:
                shutil.rmtree(work / r["case"], ignore_errors=True)


if __name__ == "__main__":
    main()
