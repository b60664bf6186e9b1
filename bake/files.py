"""Atomic file writes and content hashes, shared by every stage that writes output."""
from __future__ import annotations

import hashlib
import io
import json
import math
import os
import re
import socket
import tempfile
from pathlib import Path
from typing import Any, BinaryIO, Callable

import numpy as np


def _file_mode() -> int:
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


_FILE_MODE = _file_mode()


class BakeError(Exception):
    """Bad input or settings: one line naming the object (or file) and the problem. CLI exit code 2."""


def sha256_bytes(data: bytes) -> str:
    """Hex SHA-256 of a byte string."""
    return hashlib.sha256(data).hexdigest()


def sha256_file(path: Path) -> str:
    """Hex SHA-256 of a file's content, read in 1 MiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


#: The most characters of a value that an error line echoes (`shown`).
SHOWN = 80


def shown(value: Any, limit: int = SHOWN) -> str:
    """`value` as an error line shows it: its str, cut to `limit` characters with its length when longer (a
    file name of 300 characters, a value of megabytes in a pipeline file)."""
    text = str(value)
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text):,} characters)"


def canonical_json(value: Any) -> bytes:
    """JSON with sorted keys and fixed separators: equal values give equal bytes (for hashes and outputs)."""
    return (json.dumps(value, sort_keys=True, indent=1, allow_nan=False) + "\n").encode()


#: Suffix of `atomic_write`'s temporary files, named .<file>.<pid>.<random>.tmp beside their target.
TEMP_SUFFIX = ".tmp"
#: This host in temporary file names (8 hex digits of its name): another host's pids mean nothing here.
_HOST = hashlib.sha256(socket.gethostname().encode()).hexdigest()[:8]
_TEMP = re.compile(r"^\..+\.([0-9a-f]{8})-(\d+)\.[^.]+\.tmp$")
#: Folder depths under OUT that bakes write into (OUT/cache/<stage>/<key>.npy is the deepest).
_DEPTHS = ("", "*/", "*/*/")


def remove_stale(folder: Path) -> list[Path]:
    """Remove the temporary files (`atomic_write`) in `folder` and the two levels under it whose writer, a
    process of this host, is gone (a bake killed while writing); a live writer's (another bake into the
    same folder) and other hosts' are kept. Returns those removed."""
    removed = []
    for path in (p for depth in _DEPTHS for p in Path(folder).glob(f"{depth}.*{TEMP_SUFFIX}")):
        m = _TEMP.match(path.name)
        if not m or m.group(1) != _HOST or not path.is_file():
            continue
        try:
            os.kill(int(m.group(2)), 0)
            continue  # alive (or pid reused: left for a later bake)
        except ProcessLookupError:
            pass
        except (PermissionError, OverflowError, ValueError):
            continue  # another user's live process, or not a pid
        try:
            path.unlink()
            removed.append(path)
        except FileNotFoundError:
            pass
    return removed


def memory_available() -> int | None:
    """Bytes of memory available to a new allocation without swapping (Linux MemAvailable), or None."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def atomic_write(path: Path, data: bytes) -> None:
    """Write `data` to `path` through a temporary file in the same folder and a rename.

    A reader (or an interrupted bake) sees either the old file or the new one, never a torn one.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # The writer's host and pid in the name: a later bake on this host removes the files of writers no longer
    # alive (`remove_stale`).
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.{_HOST}-{os.getpid()}.", suffix=TEMP_SUFFIX, dir=path.parent)
    try:
        os.fchmod(fd, _FILE_MODE)  # mkstemp makes 0600; outputs are ordinary files for the team to read
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def memo_path(*parts: str) -> Path | None:
    """A file of the user's memo cache: $XDG_CACHE_HOME (or ~/.cache)/conviction-bake/<parts>, for results
    that depend only on what their name says (scipy's Sobol points, parsed sources); None without a home."""
    try:
        root = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    except RuntimeError:
        return None
    return root.joinpath("conviction-bake", *parts)


def write_memo(path: Path | None, data: bytes) -> None:
    """`atomic_write` a memo file; a read-only or missing home only means computing it again next time."""
    if path is not None:
        try:
            atomic_write(path, data)
        except OSError:
            pass


#: The header np.save writes: dtype, order and shape as a Python dict literal.
_NPY_HEADER = re.compile(r"\{'descr': '([^']+)', 'fortran_order': (True|False), 'shape': \(([0-9, ]*)\), \}")


def load_npy(stream: BinaryIO) -> np.ndarray:
    """The next .npy record of `stream`, as np.save writes it (no pickles), read without `ast`: np.load
    parses the header with ast.literal_eval, and CPython 3.11's AST constructor is not thread-safe
    (python/cpython#106905: "AST constructor recursion depth mismatch" in bake threads). ValueError where
    the bytes are not a whole record."""
    magic = stream.read(8)
    if len(magic) != 8 or magic[:6] != b"\x93NUMPY" or magic[6] not in (1, 2, 3):
        raise ValueError("not an .npy record")
    length = int.from_bytes(stream.read(2 if magic[6] == 1 else 4), "little")
    raw = stream.read(length)
    header = _NPY_HEADER.match(raw.decode("latin1" if magic[6] < 3 else "utf8"))
    if header is None or len(raw) != length:
        raise ValueError("an .npy header this reader does not take")
    dtype = np.dtype(header[1])
    shape = tuple(int(n) for n in header[3].split(",") if n.strip())
    size = math.prod(shape) * dtype.itemsize
    data = stream.read(size)
    if len(data) != size:
        raise ValueError("an .npy record cut short")
    return np.frombuffer(bytearray(data), dtype).reshape(shape, order="F" if header[2] == "True" else "C")


def memo_array(parts: tuple[str, ...], compute: Callable[[], np.ndarray], shape: tuple[int, ...]) -> np.ndarray:
    """A float64 array of `shape` memoized on disk (`memo_path(*parts)`, the parts naming everything it
    depends on): read back when the file is there and whole, else computed and written. Read-only."""
    path = memo_path(*parts)
    out = None
    if path is not None and path.is_file():
        try:
            with open(path, "rb") as stream:
                out = load_npy(stream)
        except (OSError, ValueError):  # unreadable or cut short: computed again
            out = None
    if out is None or out.shape != tuple(shape) or out.dtype != np.float64:
        out = np.asarray(compute(), np.float64)
        buffer = io.BytesIO()
        np.save(buffer, out)
        write_memo(path, buffer.getvalue())
    out.flags.writeable = False  # shared by every caller
    return out


def npy_bundle(meta: dict, arrays: list) -> bytes:
    """Cache bytes of a task result: `meta` as JSON text, then each array, all as consecutive .npy records
    (no pickles, so a cache file can never run code)."""
    buf = io.BytesIO()
    for arr in [np.array(json.dumps(meta, sort_keys=True))] + list(arrays):
        np.save(buf, arr, allow_pickle=False)
    return buf.getvalue()


def read_npy_bundle(data: bytes, count: int, what: str) -> tuple[dict, list]:
    """(meta, `count` arrays) of `npy_bundle` bytes; unreadable bytes raise BakeError naming `what`."""
    buf = io.BytesIO(data)
    try:
        meta = json.loads(str(load_npy(buf)))
        return meta, [load_npy(buf) for _ in range(count)]
    except ValueError:
        raise BakeError(f"{what} is unreadable; delete OUT/cache and re-bake") from None


#: Windows device names, reserved in any case and with any extension ("con.json" is the console there).
_RESERVED = re.compile(r"(con|prn|aux|nul|com[0-9]|lpt[0-9])(\..*)?", re.IGNORECASE)
#: Longest stem kept whole: with a suffix and the '_k' of a collision it stays far under the 255 bytes of
#: a file name (and Windows' 260-character paths need short names).
MAX_STEM = 96


def file_stems(names: list[str]) -> dict[str, str]:
    """A safe, distinct, portable file name stem for each object name: characters other than letters,
    digits, '.', '_' and '-' become '_', leading and trailing dots go (no hidden files, no '..', no name
    Windows trims), Windows device names (CON, nul, LPT1...) get a leading '_', names longer than
    MAX_STEM are cut and end in 8 hex digits of their hash, and names that then collide, even only in
    case (case-insensitive file systems), get '_2', '_3', ... in order. A node name never picks a path
    outside its folder."""
    out: dict[str, str] = {}
    taken: set[str] = set()
    for name in names:
        stem = re.sub(r"[^A-Za-z0-9._-]", "_", name).strip(".") or "object"
        if _RESERVED.fullmatch(stem):
            stem = "_" + stem
        if len(stem) > MAX_STEM:
            stem = f"{stem[:MAX_STEM - 9]}_{sha256_bytes(name.encode())[:8]}"
        candidate, k = stem, 1
        while candidate.lower() in taken:
            k += 1
            candidate = f"{stem}_{k}"
        taken.add(candidate.lower())
        out[name] = candidate
    return out
