"""The pipeline file (`pipeline.yaml`): tag rules and stage parameters, plus `--set stage.key=value`."""
from __future__ import annotations

import copy
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from .files import BakeError


@dataclass
class Config:
    """tags: tag -> name globs; stages: stage -> parameter overrides (validated by each stage's Settings)."""

    tags: dict[str, list[str]] = field(default_factory=dict)
    stages: dict[str, dict] = field(default_factory=dict)
    path: Path | None = None


def load(path: Path | None, known_stages: set[str]) -> Config:
    """Read a pipeline file (yaml.safe_load only); None gives the built-in defaults."""
    if path is None:
        return Config()
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_bytes().decode("utf-8")) or {}
    except (OSError, yaml.YAMLError) as e:
        raise BakeError(f"{path}: cannot read pipeline file ({str(e).splitlines()[0]})") from None
    except UnicodeDecodeError as e:
        raise BakeError(f"{path}: a pipeline file is UTF-8 text; byte {e.start} is not ({e.reason})") from None
    except RecursionError:
        raise BakeError(f"{path}: pipeline file nested deeper than the YAML parser allows") from None
    if not isinstance(data, dict) or set(data) - {"tags", "stages"}:
        raise BakeError(f"{path}: a pipeline file has only 'tags:' and 'stages:' at the top level")
    tags = data.get("tags") or {}
    if not isinstance(tags, dict) or not all(isinstance(g, list) and all(isinstance(x, str) for x in g)
                                             for g in tags.values()):
        raise BakeError(f"{path}: 'tags:' must map each tag to a list of name globs")
    stages = data.get("stages") or {}
    if not isinstance(stages, dict):
        raise BakeError(f"{path}: 'stages:' must map stage names to their parameters")
    unknown = sorted(set(stages) - known_stages)
    if unknown:
        raise BakeError(f"{path}: unknown stage(s) {unknown} (known: {sorted(known_stages)})")
    for name, params in stages.items():
        if params is not None and not isinstance(params, dict):
            raise BakeError(f"{path}: stages.{name} must map parameter names to values, got {params!r:.60}")
    return Config(tags, {k: dict(v or {}) for k, v in stages.items()}, path)


def with_overrides(config: Config, assignments: list[str], known_stages: set[str]) -> Config:
    """Apply `stage.key=value` strings (value parsed as YAML: numbers, inf, lists, null)."""
    out = copy.deepcopy(config)
    for a in assignments:
        lhs, eq, rhs = a.partition("=")
        stage, dot, key = lhs.strip().partition(".")
        if not eq or not dot or not key:
            raise BakeError(f"--set {a}: expected stage.key=value")
        if stage not in known_stages:
            raise BakeError(f"--set {a}: unknown stage '{stage}' (known: {sorted(known_stages)})")
        try:
            value = yaml.safe_load(rhs)
        except yaml.YAMLError:
            raise BakeError(f"--set {a}: cannot parse value '{rhs}'") from None
        out.stages.setdefault(stage, {})[key] = value
    return out
