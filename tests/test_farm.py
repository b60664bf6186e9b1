"""Farm bakes (`bake.farm`) on a real Dask LocalCluster of 2 worker processes: the same bytes as --jobs 2,
also when a worker is killed mid-task, and no dask import on the default path."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from bake import config, farm as farm_mod, pipeline, registry
from bake.files import sha256_file
from bake.scene import load_level
from conftest import grid, quad, write_level

ROOT = Path(__file__).resolve().parent.parent
FAST = {"vertex_ao": {"samples": 64}, "lightmap_ao": {"samples": 64}, "ao_fields": {"samples": 64}}


def _hashes(out: Path) -> dict:
    return {p.relative_to(out).as_posix(): sha256_file(p) for p in sorted(out.rglob("*")) if p.is_file()
            and p.name not in ("report.json", "report.html")}


def _plan(level: Path, out: Path, stages: dict):
    cfg = config.load(ROOT / "pipeline.yaml", set(registry.STAGES))
    cfg = config.Config(stages={**cfg.stages, **{k: {**cfg.stages.get(k, {}), **v} for k, v in stages.items()}},
                        tags=cfg.tags)
    return pipeline.make_plan(load_level(level, cfg.tags), cfg, out)


@pytest.fixture(scope="module")
def farm():
    f = farm_mod.connect("local:2")
    yield f
    f.close()


def test_the_market_through_a_local_cluster_gives_the_bytes_of_jobs_2(tmp_path, farm):
    """Every stage's outputs, level.glb, the manifest and the cache: equal byte for byte (the reports hold
    timings). The report still counts the rays the workers cast."""
    market = ROOT / "assets" / "market" / "market.glb"
    pipeline.run(_plan(market, tmp_path / "j2", FAST), 2)
    rep = pipeline.run(_plan(market, tmp_path / "farm", FAST), 2, farm=farm)
    a, b = _hashes(tmp_path / "j2"), _hashes(tmp_path / "farm")
    assert len(a) > 100 and a == b
    assert rep["stages"]["lightmap_ao"]["totals"]["rays"] > 0


def test_a_worker_killed_mid_task_is_retried_with_the_same_bytes(tmp_path, farm):
    """A floor under a table top at 1024 samples (a task of seconds): one worker process is killed
    (SIGKILL) while it bakes; its nanny starts another, Dask runs the task again, and the outputs equal a
    local bake's."""
    v, f, n = grid(120, -4.0, 4.0, -4.0, 4.0)
    top_v, top_f = quad((-1, -0.5, 1), (1, -0.5, 1), (1, 0.5, 1), (-1, 0.5, 1))
    level = write_level(tmp_path / "level.glb", [
        {"name": "floor", "vertices": v, "faces": f, "normals": n, "tags": ["structural"]},
        {"name": "top", "vertices": top_v, "faces": top_f, "tags": ["structural"]}])
    stages = {"vertex_ao": {"samples": 1024, "method": "point", "receivers": ["structural"], "coarse": "warn"},
              "lightmap_ao": {"receivers": []}, "ao_fields": {"receivers": [], "measure": []}, "occluders": {"sources": []}}
    pipeline.run(_plan(level, tmp_path / "local", stages), 2)
    pids = farm.client.run(os.getpid)
    done: dict = {}
    baking = threading.Thread(target=lambda: done.update(rep=pipeline.run(_plan(level, tmp_path / "farm", stages), 2,
                                                                          farm=farm)))
    baking.start()
    killed = None
    deadline = time.monotonic() + 60
    while killed is None and time.monotonic() < deadline and baking.is_alive():
        busy = [w for w, keys in farm.client.processing().items() if any(str(k).startswith("vertex_ao") for k in keys)]
        if busy:
            time.sleep(0.5)  # well into the task
            killed = pids[busy[0]]
            os.kill(killed, signal.SIGKILL)
        time.sleep(0.05)
    baking.join(180)
    assert killed is not None, "no task was seen running"
    assert not baking.is_alive() and "rep" in done
    assert _hashes(tmp_path / "farm") == _hashes(tmp_path / "local")
    assert killed not in farm.client.run(os.getpid).values()


def test_a_bad_scheduler_is_one_error_line():
    """local:0 and local:x (no worker count): one BakeError each, naming the option."""
    from bake.files import BakeError

    for address in ("local:0", "local:x"):
        with pytest.raises(BakeError, match="--scheduler"):
            farm_mod.connect(address)


def test_the_default_path_does_not_import_dask(tmp_path):
    """`bake plan` (the CLI, the level's import and plan) without --scheduler imports neither dask nor
    distributed: the default path's import time is unchanged (`pipeline.run` imports `bake.farm` only for a
    farm, and it imports distributed only in `connect` and on workers)."""
    code = ("import sys; from bake.cli import main\n"
            "try:\n    main(['plan', 'assets/market/market.glb', '-o', sys.argv[1]])\nexcept SystemExit:\n    pass\n"
            "print(sorted({m.split('.')[0] for m in sys.modules} & {'dask', 'distributed'}))")
    out = subprocess.run([sys.executable, "-c", code, str(tmp_path / "out")], capture_output=True, text=True,
                         cwd=ROOT, check=True)
    assert "vertex_ao" in out.stdout and out.stdout.strip().splitlines()[-1] == "[]"
