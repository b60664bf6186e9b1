"""The pipeline file (`pipeline.yaml`): tag rules and stage parameters, plus `--set stage.key=value`."""
from __future__ import annotations

import copy
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from .files import BakeError, shown


@dataclass
class Config:
    """tags: tag -> name globs; stages: stage -> parameter overrides (validated by each stage's Settings)."""

    tags: dict[str, list[str]] = field(default_factory=dict)
    stages: dict[str, dict] = field(default_factory=dict)
    path: Path | None = None


#: The most values (scalars, lists and mappings) a pipeline file may hold once its aliases are expanded: a
#: real one holds a few hundred; a YAML alias bomb ("billion laughs") holds 9^9 from a few lines.
MAX_VALUES = 100_000


def _expanded(node: yaml.Node, sizes: dict[int, int], open_: set[int]) -> int:
    """How many values `node` stands for with every alias expanded, counted on the composed graph (where an
    alias is the node it names, shared) without expanding it. A node inside itself is unbounded."""
    key = id(node)
    if key in sizes:
        return sizes[key]
    if key in open_:
        return MAX_VALUES + 1
    open_.add(key)
    children = [n for pair in node.value for n in pair] if isinstance(node, yaml.MappingNode) else \
        node.value if isinstance(node, yaml.SequenceNode) else []
    total = 1
    for child in children:
        total += _expanded(child, sizes, open_)
        if total > MAX_VALUES:
            break
    open_.discard(key)
    sizes[key] = total
    return total


def _safe_load(text: str, path: Path):
    """yaml.safe_load of a pipeline file, refused (BakeError) before construction when its aliases expand
    past MAX_VALUES."""
    node = yaml.compose(text, Loader=yaml.SafeLoader)
    if node is None:
        return None
    if _expanded(node, {}, set()) > MAX_VALUES:
        raise BakeError(f"{path}: the pipeline file's aliases expand to more than {MAX_VALUES:,} values "
                        f"(a YAML alias bomb?): write the values out")
    return yaml.safe_load(text)


def load(path: Path | None, known_stages: set[str]) -> Config:
    """Read a pipeline file (yaml.safe_load only, aliases bounded); None gives the built-in defaults."""
    if path is None:
        return Config()
    path = Path(path)
    try:
        data = _safe_load(path.read_bytes().decode("utf-8"), path) or {}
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
        raise BakeError(f"{path}: unknown stage(s) {shown(unknown)} (known: {sorted(known_stages)})")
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
