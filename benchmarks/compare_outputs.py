"""Compare two baked level directories file by file, as a refactor must leave them: every file but the
reports byte-identical, or differing only in code-version strings (EXR `bake_code_version` headers, the
manifest's code versions and the hashes of files that differ only so).

Usage: python benchmarks/compare_outputs.py OUT_A OUT_B   (exit 1 when any file differs otherwise)
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from bake.formats.images import read_exr

REPORTS = {"report.json", "report.html"}


def _files(out: Path) -> set[str]:
    return {p.relative_to(out).as_posix() for p in out.rglob("*")
            if p.is_file() and not p.relative_to(out).as_posix().startswith("cache/")}


def _same_exr(a: Path, b: Path) -> bool:
    """Equal channels and equal headers but for the code version."""
    (ca, ha), (cb, hb) = read_exr(a), read_exr(b)
    strip = {"bake_code_version"}
    return ca.keys() == cb.keys() and all(np.array_equal(ca[k], cb[k]) for k in ca) and \
        {k: str(v) for k, v in ha.items() if k not in strip} == {k: str(v) for k, v in hb.items() if k not in strip}


def _without_versions(value, modulo: set[str]):
    """A manifest with its code versions and the hashes of the `modulo` files blanked."""
    if isinstance(value, dict):
        return {k: ("*" if k == "code_version" or k in modulo else _without_versions(v, modulo))
                for k, v in value.items()}
    if isinstance(value, list):
        return [_without_versions(v, modulo) for v in value]
    return value


def compare(a: Path, b: Path) -> list[tuple[str, str]]:
    """(file, verdict) for every file of either directory: identical, code version only, or why it differs."""
    out, modulo = [], set()
    names = sorted((_files(a) | _files(b)) - REPORTS - {"manifest.json"})
    for name in names:
        pa, pb = a / name, b / name
        if not pa.is_file() or not pb.is_file():
            out.append((name, f"only in {a if pa.is_file() else b}"))
        elif pa.read_bytes() == pb.read_bytes():
            out.append((name, "identical"))
        elif name.endswith(".exr") and _same_exr(pa, pb):
            out.append((name, "code version only"))
            modulo.add(name)
        else:
            out.append((name, "DIFFERS"))
    ma, mb = (json.loads((d / "manifest.json").read_text()) for d in (a, b))
    if ma == mb:
        out.append(("manifest.json", "identical"))
    elif _without_versions(ma, modulo) == _without_versions(mb, modulo):
        out.append(("manifest.json", "code version only"))
    else:
        out.append(("manifest.json", "DIFFERS"))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("a", type=Path)
    ap.add_argument("b", type=Path)
    args = ap.parse_args()
    rows = compare(args.a, args.b)
    for name, verdict in rows:
        print(f"{verdict:<18} {name}")
    bad = [n for n, v in rows if v not in ("identical", "code version only")]
    print(f"{len(rows) - len(bad)} of {len(rows)} files equal (reports not compared)")
    sys.exit(1 if bad else 0)


if __name__ == "__main__":
    main()
