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
from ..files import BakeError

#: Seconds a save must be quiet before the re-bake starts (editors write a file in several steps).
SETTLE = 0.05


def watch(level: Path, out: Path, cfg: config_mod.Config, frames: Callable[[], dict], reloads: int | None = None,
          jobs: int = 1, on_reload: Callable[[dict], None] | None = None, timeout: float | None = None) -> list[dict]:
    """Watch `level`; on each change re-bake into `out` (`pipeline.bake_level`) and call `frames()` (the
    previewer's render of OUT). Stops after `reloads` round trips or `timeout` seconds without one (None:
    never). Returns per round trip {"seconds": save seen -> frames done, "bake_seconds", "baked": objects
    baked again per stage, by name}; `on_reload` gets each as it happens. A bake that fails (bad input) is reported
    in its entry ("error") and the watch goes on: the previous outputs stay."""
    from watchdog.events import FileSystemEventHandler
    from watchdog.observers import Observer

    level = Path(level).resolve()
    changed = threading.Event()

    class Handler(FileSystemEventHandler):
        def on_any_event(self, event):
            paths = [getattr(event, "src_path", ""), getattr(event, "dest_path", "")]
            if any(p and Path(p).resolve() == level for p in paths):
                changed.set()

    observer = Observer()
    observer.schedule(Handler(), str(level.parent), recursive=False)
    observer.start()
    trips: list[dict] = []
    try:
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
                trip["baked"] = {name: sorted(o["name"] for o in st.get("objects", []) if not o.get("cached", False))
                                 for name, st in rep["stages"].items() if st["status"] == "ran"}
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
