"""`bake preview OUT --watch LEVEL`: the artist's loop. The level file is watched (watchdog); each save
re-bakes it into OUT through the planner's cache (only what changed is baked again: a moved prop's field
and AO, never the untouched lightmaps) and renders the frames again. Each round trip (the save seen to the
new frames written) is timed."""
from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Callable

from .. import config as config_mod, pipeline
from ..extras import require
from ..files import BakeError

#: Seconds a save must be quiet before the re-bake starts (editors write a file in several steps).
SETTLE = 0.05


def watch(level: Path, out: Path, cfg: config_mod.Config, frames: Callable[[], dict], reloads: int | None = None,
          jobs: int = 1, on_reload: Callable[[dict], None] | None = None, timeout: float | None = None,
          on_ready: Callable[[], None] | None = None) -> list[dict]:
    """Watch `level`; on each change re-bake into `out` (`pipeline.bake_level`) and call `frames()` (the
    previewer's render of OUT). Stops after `reloads` round trips or `timeout` seconds without one (None:
    never). Returns per round trip {"seconds": save seen -> frames done, "bake_seconds", "baked": objects
    baked again per stage, by name}; `on_reload` gets each as it happens, `on_ready` is called once the
    warm-up bake is done (saves from then on are round trips). A bake that fails (bad input) is reported
    in its entry ("error") and the watch goes on: the previous outputs stay."""
    require("watchdog", "--watch")
    from watchdog.events import FileSystemEventHandler
    from watchdog.observers import Observer

    level = Path(level).resolve()
    changed = threading.Event()

    class Handler(FileSystemEventHandler):
        def on_any_event(self, event):
            if event.event_type in ("opened", "closed_no_write"):
                return  # reads (the bake's own, an editor's) change nothing
            paths = [getattr(event, "src_path", ""), getattr(event, "dest_path", "")]
            if any(p and Path(p).resolve() == level for p in paths):
                changed.set()

    observer = Observer()
    observer.schedule(Handler(), str(level.parent), recursive=False)
    observer.start()
    trips: list[dict] = []
    try:
        # A warm-up bake (all cached when OUT is up to date): the first save then finds the stages' modules
        # imported, their compiled loops loaded and the memo caches read (2-3 s of a cold process).
        try:
            if any(_baked(pipeline.bake_level(level, cfg, out, jobs=jobs)).values()):
                frames()
        except BakeError:
            pass  # a level saved half-way: the save's own change follows
        if on_ready:
            on_ready()
        while reloads is None or len(trips) < reloads:
            if not changed.wait(timeout):
                break
            seen = time.perf_counter()
            while changed.is_set():  # settle: a save in several writes is one change
                changed.clear()
                time.sleep(SETTLE)
            trip: dict = {}
            try:
                rep = pipeline.bake_level(level, cfg, out, jobs=jobs)
                trip["bake_seconds"] = rep["seconds"]
                trip["baked"] = _baked(rep)
                trip["frames"] = frames()
            except BakeError as e:  # a bad save: reported, the watch goes on
                trip["error"] = str(e)
            trip["seconds"] = time.perf_counter() - seen
            trips.append(trip)
            if on_reload:
                on_reload(trip)
    finally:
        observer.stop()
        observer.join()
    return trips


def _baked(report: dict) -> dict[str, list[str]]:
    """Per stage that ran, the objects it baked (not from the cache), by name."""
    return {name: sorted(o["name"] for o in st.get("objects", []) if not o.get("cached", False))
            for name, st in report["stages"].items() if st["status"] == "ran"}
