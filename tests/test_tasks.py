"""Task grouping (`bake.tasks`): which structures occlude which receiver."""
from __future__ import annotations

import numpy as np

from bake import tasks
from bake.vertex_ao import stage as vertex_ao
from bake.scene import Level, SceneObject


def _cube(name: str, node: int, x: float) -> SceneObject:
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float) + [x, 0, 0]
    return SceneObject(name, node, node, v, np.tile([0.0, 0.0, 1.0], (4, 1)), np.array([[0, 1, 2], [0, 1, 3]]),
                       [], frozenset({"structural"}))


def test_structures_occlude_the_receivers_within_their_reach(monkeypatch):
    """D = 2: a structure 1.5 away occludes, one 9 away does not, and one 2 + 1e-6 away does (its faces can
    be hit within D from origins lifted off the surface: the margin); D = inf reaches all. Sets whose
    scenes would be too big fall back to all."""
    objs = [_cube("a", 0, 0.0), _cube("b", 1, 2.5), _cube("c", 2, 10.0), _cube("d", 3, 13.0 + 1e-6)]
    level = Level(None, "t", None, objs, "")

    def occluders(d):
        s = vertex_ao.Settings(receivers=("structural",), distance=d)
        return {t.name: sorted(o.name for o in t.occluders) for t in tasks.group(level, lambda o: s, "x", lambda s: "v")}

    assert occluders(2.0) == {"a": ["a", "b"], "b": ["a", "b"], "c": ["c", "d"], "d": ["c", "d"]}
    assert occluders(float("inf"))["a"] == ["a", "b", "c", "d"]
    monkeypatch.setattr(tasks, "NEAR_SETS_TRIANGLES", 0)
    monkeypatch.setattr(tasks, "NEAR_SETS_LIMIT", 0)
    assert occluders(2.0)["a"] == ["a", "b", "c", "d"]
