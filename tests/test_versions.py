"""Code versions derived from the import graph (`bake.versions`): a stage's cache survives edits to code it
does not run and to comments anywhere, and goes stale on edits to code it does run or to a library it uses."""
from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from bake import registry, versions

STAGE_MODULES = {name: stage.module for name, stage in registry.STAGES.items()}


@pytest.fixture
def package(tmp_path):
    """A copy of the bake package to edit."""
    root = tmp_path / "bake"
    shutil.copytree(versions.PACKAGE, root, ignore=shutil.ignore_patterns("__pycache__"))
    return root


def _all(root: Path) -> dict[str, str]:
    return {name: versions.code_version(module, root) for name, module in STAGE_MODULES.items()}


def _edit(path: Path, old: str, new: str) -> None:
    text = path.read_text()
    assert old in text
    path.write_text(text.replace(old, new, 1))


def test_the_copy_has_the_installed_versions(package):
    assert _all(package) == {name: stage.code_version for name, stage in registry.STAGES.items()}


def test_stages_do_not_import_each_other():
    """Shared estimation lives in the estimator: no stage's closure holds another stage's module."""
    for name, module in STAGE_MODULES.items():
        modules, _ = versions.closure(module)
        others = {m for m in STAGE_MODULES.values() if m != module}
        assert not others & set(modules), name
        assert "bake.ao.estimator" in modules or name in ("occluders",)


def test_a_comment_or_docstring_edit_keeps_every_cache(package):
    before = _all(package)
    _edit(package / "vertex_ao" / "stage.py", "import math\n", "import math  # a comment\n# another\n")
    _edit(package / "ao" / "estimator.py", '"""The RQMC AO estimator', '"""The randomised QMC AO estimator')
    assert _all(package) == before


def test_a_code_edit_invalidates_exactly_the_stages_that_import_it(package):
    before = _all(package)
    _edit(package / "vertex_ao" / "stage.py", "NAME = \"vertex_ao\"\n", "NAME = \"vertex_ao\"\nUNUSED = 1\n")
    after = _all(package)
    assert after["vertex_ao"] != before["vertex_ao"]
    assert {k: v for k, v in after.items() if k != "vertex_ao"} == {k: v for k, v in before.items() if k != "vertex_ao"}
    _edit(package / "lightmaps" / "seams.py", "import numpy as np\n", "import numpy as np\nUNUSED = 1\n")
    again = _all(package)
    assert again["lightmap_ao"] != after["lightmap_ao"]
    assert {k: v for k, v in again.items() if k != "lightmap_ao"} == {k: v for k, v in after.items() if k != "lightmap_ao"}
    _edit(package / "ao" / "sampling.py", "import numpy as np\n", "import numpy as np\nUNUSED = 1\n")
    assert all(v != again[k] for k, v in _all(package).items())


def test_a_library_version_invalidates_the_stages_that_import_it(monkeypatch):
    """xatlas shapes only the lightmaps; meshoptimizer only the occluders."""
    before = {name: stage.code_version for name, stage in registry.STAGES.items()}
    real = versions.metadata.version
    monkeypatch.setattr(versions.metadata, "version",
                        lambda d: "99.0" if d.replace("_", "-").lower() in ("xatlas", "meshoptimizer") else real(d))
    after = {name: versions.code_version(module) for name, module in STAGE_MODULES.items()}
    assert {k for k in before if before[k] != after[k]} == {"lightmap_ao", "occluders"}


#: The package's layers, lowest first: a module imports only from its own layer's node or a lower layer
#: (docs/ARCHITECTURE.md, "Layout"). A node is a subpackage of `bake` or a module at its root.
LAYERS = [
    {"files", "geometry", "compiled"},
    {"extras", "tags", "npm"},
    {"settings", "config", "versions"},
    {"formats"},
    {"scene"},
    {"gpu"},
    {"raytrace"},
    {"tasks"},
    {"stage"},
    {"ao", "visibility"},
    {"vertex_ao", "lightmaps", "fields", "characters", "occluders"},
    {"registry", "output", "report"},
    {"farm"},
    {"pipeline", "study", "validate"},
    {"preview"},
    {"webreport"},
    {"cli"},
]


def _modules(root: Path = versions.PACKAGE) -> list[str]:
    names = []
    for path in sorted(root.rglob("*.py")):
        parts = path.relative_to(root.parent).with_suffix("").parts
        names.append(".".join(parts[:-1] if parts[-1] == "__init__" else parts))
    return names


def _imports(module: str) -> set[str]:
    """The `bake` modules `module` imports directly, its own packages left out (`from . import x` names its
    package, which Python has run before the module)."""
    _, names, members = versions._source(module, versions.PACKAGE)
    return {n for n in names | members if n.startswith("bake.") and not module.startswith(n + ".")
            and versions._file(n, versions.PACKAGE) is not None}


def test_imports_point_down_the_layers_with_no_cycle():
    """Every import goes to the same node or a lower layer (so the node graph has no cycle, and no module
    of the previewer, the CLI or the pipeline is imported by a stage), and the module graph has no cycle."""
    layer = {node: i for i, nodes in enumerate(LAYERS) for node in nodes}
    modules = _modules()
    nodes = {m.split(".")[1] for m in modules if m != "bake"}
    assert nodes == set(layer), "a node of the package is not in LAYERS, or LAYERS names a missing one"
    upward = [(m, d) for m in modules if m != "bake" for d in _imports(m)
              if m.split(".")[1] != d.split(".")[1] and layer[d.split(".")[1]] >= layer[m.split(".")[1]]]
    assert not upward, upward
    graph = {m: _imports(m) for m in modules}
    state: dict[str, int] = {}

    def visit(m: str, path: tuple[str, ...]) -> None:
        state[m] = 1
        for d in graph.get(m, ()):
            assert state.get(d) != 1, f"import cycle: {' -> '.join(path + (d,))}"
            if d not in state:
                visit(d, path + (d,))
        state[m] = 2

    for m in modules:
        if m not in state:
            visit(m, (m,))


def test_a_previewer_or_gpu_edit_keeps_every_stage_cache(package):
    """An edit of any module of the previewer, the GL layer, the CLI or validate leaves every stage's code
    version (so every cache) as it was: the previewer is not part of a bake."""
    before = _all(package)
    edited = sorted(package.glob("preview/*.py")) + sorted(package.glob("gpu/*.py")) + [
        package / "cli.py", package / "validate.py", package / "visibility" / "culling.py"]
    for path in edited:
        path.write_text(path.read_text() + "\nEDITED = 1\n")
    assert _all(package) == before


def test_the_peel_backend_enters_a_code_version_only_when_selected():
    """The depth-peel backend (and the GL context under it) is in a task's code version when its settings
    select `backend: peel`, and in no stage's otherwise."""
    from bake import config, pipeline

    for name, stage in registry.STAGES.items():
        modules, _ = versions.closure(stage.module)
        assert not {"bake.raytrace.peel", "bake.gpu.gl"} & set(modules), name
    for name in ("vertex_ao", "lightmap_ao", "ao_fields"):
        stage = registry.STAGES[name]
        ray, _ = pipeline.stage_settings(stage, config.Config(stages={name: {}}))
        peel, _ = pipeline.stage_settings(stage, config.Config(stages={name: {"backend": "peel"}}))
        assert stage.version(ray) == stage.code_version != stage.version(peel)
        assert stage.version(peel) == versions.code_version(stage.module, extra=("bake.raytrace.peel",))
        modules, external = versions.closure(stage.module, extra=("bake.raytrace.peel",))
        assert {"bake.raytrace.peel", "bake.gpu.gl"} <= set(modules) and "moderngl" in external
