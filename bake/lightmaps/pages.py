"""Shared lightmap pages: object rectangles packed onto few pages, gutters filled, written as EXR and PNG.

Engines want few lightmap textures, so every receiver's rectangle (`charts`) goes onto shared pages of
`page_size` texels by a deterministic shelf packer (tallest first). A page then shrinks to the power of two
its content needs, and every texel no rectangle filled takes its nearest filled texel's value, so mips
never average in unbaked texels (`fill.fill_nearest`).
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field

import numpy as np

from ..formats import images
from . import fill


@dataclass
class Placement:
    """Where an object's rectangle sits: page index and top-left texel."""

    page: int
    x: int
    y: int


@dataclass
class Page:
    """One page: final AO (h, w) float32, how many texels are covered (baked) and filled by some rectangle,
    and the objects on it."""

    image: np.ndarray
    covered: int
    filled: int
    objects: list[str] = field(default_factory=list)


def _pow2(n: int, cap: int) -> int:
    return min(cap, 1 << max(0, int(n - 1).bit_length()))


def pack(sizes: list[tuple[int, int]], page_size: int) -> list[Placement]:
    """Places rectangles (w, h), each at most page_size a side, on pages: shelves, tallest first, first fit.
    Ties keep input order, so equal inputs always pack the same way."""
    order = sorted(range(len(sizes)), key=lambda i: (-sizes[i][1], -sizes[i][0], i))
    pages: list[dict] = []  # per page: shelves [y, height, x cursor], y cursor
    out: dict[int, Placement] = {}
    for i in order:
        w, h = sizes[i]
        spot = None
        for p, page in enumerate(pages):
            shelf = next((s for s in page["shelves"] if s[1] >= h and s[2] + w <= page_size), None)
            if shelf:
                spot = Placement(p, shelf[2], shelf[0])
                shelf[2] += w
                break
            if page["y"] + h <= page_size:
                page["shelves"].append([page["y"], h, w])
                spot = Placement(p, 0, page["y"])
                page["y"] += h
                break
        if spot is None:
            pages.append({"shelves": [[0, h, w]], "y": h})
            spot = Placement(len(pages) - 1, 0, 0)
        out[i] = spot
    return [out[i] for i in range(len(sizes))]


def assemble(rects: list[tuple[str, np.ndarray, np.ndarray]], placements: list[Placement],
             page_size: int) -> list[tuple[Page, int, int]]:
    """Pages from rectangles (name, image (h, w), flags (h, w): nonzero where filled, 1 bit = covered) and
    their placements: per page the Page and its (width, height)."""
    count = max((p.page for p in placements), default=-1) + 1
    out = []
    for k in range(count):
        mine = [(r, p) for r, p in zip(rects, placements) if p.page == k]
        width = _pow2(max(p.x + r[1].shape[1] for r, p in mine), page_size)
        height = _pow2(max(p.y + r[1].shape[0] for r, p in mine), page_size)
        image, known = np.zeros((height, width)), np.zeros((height, width), bool)
        covered = 0
        for (name, img, flags), p in mine:
            h, w = img.shape
            has = flags > 0
            image[p.y:p.y + h, p.x:p.x + w][has] = img[has]
            known[p.y:p.y + h, p.x:p.x + w] |= has
            covered += int(np.count_nonzero(flags & 1))
        page = Page(fill.fill_nearest(image, known).astype(np.float32), covered, int(known.sum()),
                    [r[0] for r, _ in mine])
        out.append((page, width, height))
    return out


@dataclass
class Atlas:
    """The written form of a level's lightmaps: per object the placement of each piece of its rectangle
    (`charts.Layout.pieces`, most often one), the pages with their sizes, the EXR files (name -> bytes,
    under OUT/lightmaps/) and a 16-bit PNG per page for the glTF."""

    placements: list[list[Placement]]
    pages: list[tuple[Page, int, int]]
    exr: dict[str, bytes]
    png: list[bytes]


def piece_names(name: str, pieces: int) -> list[str]:
    """The names of an object's rectangle pieces on the pages: its own name when it has one piece, else
    `name#k` for piece k (rows [k h, (k + 1) h) of its rectangle)."""
    return [name] if pieces == 1 else [f"{name}#{k}" for k in range(pieces)]


#: The pages last assembled in this process and their content hash: a watch's re-bake that left every
#: rectangle as it was (a prop moved) re-encodes only the EXR headers (market: 0.45 s of a 1.8 s round trip).
_LAST: dict = {}


def build(rects: list[tuple[str, np.ndarray, np.ndarray, int]], page_size: int, attributes: dict[str, str]) -> Atlas:
    """Pack, assemble and encode the pages of rectangles (name, image, flags, pieces: the rectangle is that
    many equal pieces stacked, each placed on its own); `attributes` go into every EXR header, with the
    page's index and its pieces' placements (`piece_names` -> [x, y, w, h])."""
    split = []  # (object index, piece name, image, flags)
    for i, (name, img, flags, pieces) in enumerate(rects):
        step = img.shape[0] // pieces
        split += [(i, piece, img[k * step:(k + 1) * step], flags[k * step:(k + 1) * step])
                  for k, piece in enumerate(piece_names(name, pieces))]
    content = hashlib.sha256(repr((page_size, [(name, img.shape, img.dtype.str, f.dtype.str) for _, name, img, f in split])).encode())
    for _, _, img, flags in split:
        content.update(np.ascontiguousarray(img))
        content.update(np.ascontiguousarray(flags))
    if _LAST.get("key") != content.digest():
        flat = pack([(img.shape[1], img.shape[0]) for _, _, img, _ in split], page_size)
        pages = assemble([(name, img, flags) for _, name, img, flags in split], flat, page_size)
        _LAST.update(key=content.digest(), flat=flat, pages=pages, png=[images.png16_bytes(p.image) for p, _, _ in pages])
    flat, pages, png = _LAST["flat"], _LAST["pages"], _LAST["png"]
    exr = {}
    for k, (page, _, _) in enumerate(pages):
        where = {name: [p.x, p.y, img.shape[1], img.shape[0]]
                 for (_, name, img, _), p in zip(split, flat) if p.page == k}
        attrs = {**attributes, "bake_page": str(k), "bake_rectangles": json.dumps(where, sort_keys=True)}
        exr[f"page_{k}.exr"] = images.exr_bytes({"Y": page.image}, attrs)
    placements: list[list[Placement]] = [[] for _ in rects]
    for (i, _, _, _), p in zip(split, flat):
        placements[i].append(p)
    return Atlas(placements, pages, exr, png)
