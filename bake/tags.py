"""Object tags: what each means, which combine, and which wins when two contradict (docs/input.md, "Tags").

An object's tags are those its node's extras.bake.tags give and those the pipeline file's name globs match.
Contradictions are resolved by `RULES`, in order, each a documented precedence with a warning (one per
rule and level, naming the objects), never an error: a glob as wide as `structural: ["*"]` must bake.
"""
from __future__ import annotations

from dataclasses import dataclass

#: Every tag an object may carry.
KNOWN = frozenset({"structural", "rigid", "field", "no_field", "character", "occluder", "no_occluder"})
#: The roles: what an object is. One without any is a `rigid` prop.
ROLES = frozenset({"structural", "rigid", "character"})


@dataclass(frozen=True)
class Rule:
    """When an object carries every tag of `when` (and is skinned, if `skinned`), `drop` is removed;
    `why` says why, in the warning."""

    when: frozenset[str]
    drop: str
    why: str
    skinned: bool = False


#: The precedences, applied in order (what may move wins over what is static: baking a moving object as
#: static structure is wrong, baking static structure as a prop only costs its lightmap).
RULES = (
    Rule(frozenset({"structural"}), "structural", "a skinned mesh moves, so it is not static structure",
         skinned=True),
    Rule(frozenset({"occluder"}), "occluder", "a skinned mesh deforms, so it cannot occlude", skinned=True),
    Rule(frozenset({"field"}), "field", "a skinned mesh deforms, so a field baked at one pose would not follow it",
         skinned=True),
    Rule(frozenset({"character", "structural"}), "structural", "a character moves, so it is not static structure"),
    Rule(frozenset({"character", "field"}), "field", "a character darkens its surroundings through its ellipsoids"),
    Rule(frozenset({"rigid", "structural"}), "structural", "a rigid prop may move, so it is not static structure"),
    Rule(frozenset({"field", "structural"}), "structural",
         "a field prop moves with its field, so it is not static structure"),
    Rule(frozenset({"occluder", "no_occluder"}), "occluder", "no_occluder wins"),
    Rule(frozenset({"field", "no_field"}), "field", "no_field wins"),
)


def resolve(tags: set[str], skinned: bool) -> tuple[frozenset[str], list[Rule]]:
    """(the object's tags after `RULES`, with `rigid` added when it has no role; the rules that applied).
    tags: known tag names (`KNOWN`); skinned: whether its mesh has a skin with joints."""
    tags = set(tags)
    applied = []
    for rule in RULES:
        if rule.when <= tags and (skinned or not rule.skinned):
            tags.discard(rule.drop)
            applied.append(rule)
    if not tags & ROLES:
        tags.add("rigid")
    return frozenset(tags), applied


def warnings(applied: dict[Rule, list[str]]) -> list[str]:
    """One warning per rule that applied, naming up to three of its objects and how many there were."""
    out = []
    for rule in RULES:
        names = applied.get(rule, [])
        if names:
            what = " and ".join(sorted(rule.when)) + (" on a skinned mesh" if rule.skinned else "")
            shown = ", ".join(names[:3]) + (f" and {len(names) - 3} more" if len(names) > 3 else "")
            out.append(f"{shown}: tagged {what}: `{rule.drop}` dropped ({rule.why})")
    return out
