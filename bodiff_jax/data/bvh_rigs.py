"""Which joint of a BVH skeleton plays which part of the SMPL body, from names and the tree.

Names are read the way rigs spell them: a namespace prefix is dropped (``mixamorig:Head``,
``Armature|Hips``), camel case and separators split into words (``LeftUpLeg`` -> left, up, leg;
``UpperArm_L`` -> upper, arm, l; ``upper_arm.L``; ``Bip01 L Thigh``), the side read from a
``left`` / ``l`` / ``right`` / ``r`` word, and what is left compared with the body parts below
(so CMU, Mixamo, HumanIK / MotionBuilder, Bandai Namco's, Rigify's deform bones, 3ds Max Biped
and the SMPL names all resolve). The tree settles the rest: the pelvis is where the two legs
meet, the chest (SMPL spine3) where the two arms meet, the elbow the nearest ancestor of the
wrist named like one (else its parent), and so on up each limb.

Roles (:data:`ROLES`): pelvis, chest, neck, head, and for each side ``left_`` / ``right_``:
collar, shoulder (the upper arm), elbow, wrist, hip (the thigh), knee, ankle, foot (the toes).
neck, the collars and the feet are optional; the others must be found, or named in a joint
map (``--joint-map FILE``: a JSON object role -> joint name).
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Mapping, Sequence

SIDED = ("collar", "shoulder", "elbow", "wrist", "hip", "knee", "ankle", "foot")
ROLES: tuple[str, ...] = ("pelvis", "chest", "neck", "head") + tuple(
    f"{s}_{p}" for p in SIDED for s in ("left", "right"))
OPTIONAL = frozenset({"neck", "left_collar", "right_collar", "left_foot", "right_foot"})

_PREFIX_WORDS = {"def", "org", "mch", "mixamorig", "bip", "bip01", "bip001", "jnt", "bn",
                 "bone", "joint", "j", "b", "ctrl", "rig", "sk", "c"}
_LEFT = {"left", "l", "lf", "lft"}
_RIGHT = {"right", "r", "rt", "rgt"}
_TWIST = ("roll", "twist", "bend", "share")
# part words -> body part, in priority order within a part
_PARTS = {
    "head": ("head",),
    "neck": ("neck", "neck1", "necklower"),
    "wrist": ("hand", "wrist"),
    "elbow": ("forearm", "lowerarm", "lowarm", "elbow", "foreArm"),
    "shoulder": ("upperarm", "uparm", "arm", "humerus", "shoulder"),
    "collar": ("clavicle", "collar", "shoulder", "collarbone"),
    "ankle": ("ankle", "foot"),
    "knee": ("knee", "lowerleg", "lowleg", "leg", "shin", "calf"),
    "hip": ("upleg", "upperleg", "thigh", "femur", "hip"),
    "foot": ("toebase", "toe", "toes", "ball", "foot", "toe0"),
}


class JointMapError(ValueError):
    """A skeleton whose SMPL parts cannot be found (the message names the file and part)."""


def words(name: str) -> list[str]:
    """The lower-case words of a joint name (namespace dropped, camel case split)."""
    base = re.split(r"[:|]", name)[-1]
    parts = re.findall(r"[A-Z]+(?=[A-Z][a-z])|[A-Z]?[a-z]+|[A-Z]+|\d+", base)
    return [p.lower() for p in parts]


def side_and_part(name: str) -> tuple[str | None, str]:
    """("left" / "right" / None, the remaining words joined): ``LeftForeArm`` -> ("left",
    "forearm"); ``Shoulder_L`` -> ("left", "shoulder"); ``spine.001`` -> (None, "spine")."""
    ws = words(name)
    while len(ws) > 1 and ws[0] in _PREFIX_WORDS:
        ws = ws[1:]
    side = None
    rest = []
    for w in ws:
        if side is None and w in _LEFT:
            side = "left"
        elif side is None and w in _RIGHT:
            side = "right"
        elif not w.isdigit():
            rest.append(w)
    if rest and rest[-1] in _PREFIX_WORDS and len(rest) > 1:
        rest = rest[:-1]
    return side, "".join(rest)


def _ancestors(parents: Sequence[int], j: int) -> list[int]:
    out = []
    while parents[j] >= 0:
        j = parents[j]
        out.append(j)
    return out


def _lca(parents: Sequence[int], a: int, b: int) -> int:
    up = [a] + _ancestors(parents, a)
    for j in [b] + _ancestors(parents, b):
        if j in up:
            return j
    raise JointMapError("the joints are in different trees")


def _is_twist(part: str) -> bool:
    return any(t in part for t in _TWIST)


def load_joint_map(path: str | os.PathLike) -> dict[str, str]:
    """A ``--joint-map`` JSON file: {role: joint name} with roles from :data:`ROLES`."""
    try:
        with open(path, encoding="utf-8") as f:
            data = json.load(f)
    except OSError as err:
        raise JointMapError(f"{path}: cannot read ({err.strerror or err})") from err
    except ValueError as err:
        raise JointMapError(f"{path}: not JSON ({err})") from err
    if not isinstance(data, dict) or not all(isinstance(v, str) for v in data.values()):
        raise JointMapError(f"{path}: expected a JSON object role -> joint name")
    unknown = sorted(set(data) - set(ROLES))
    if unknown:
        raise JointMapError(f"{path}: unknown roles {unknown}; roles are {', '.join(ROLES)}")
    return dict(data)


def find_roles(names: Sequence[str], parents: Sequence[int], *,
               joint_map: Mapping[str, str] | None = None, where: str = "BVH") -> dict[str, int]:
    """Role -> joint index (see the module docstring); raises :class:`JointMapError` naming the
    file and the first part that is missing."""
    parsed = [side_and_part(n) for n in names]
    roles: dict[str, int] = {}
    for role, joint in (joint_map or {}).items():
        if joint not in names:
            raise JointMapError(f"{where}: joint map names {joint!r} for {role}, which is not "
                                f"a joint of the file ({', '.join(names)})")
        roles[role] = list(names).index(joint)

    def by_name(part: str, side: str | None, among: Sequence[int] | None = None) -> int | None:
        pool = range(len(names)) if among is None else among
        for word in _PARTS[part]:
            for j in pool:
                s, p = parsed[j]
                if s == side and p == word.lower():
                    return j
        return None

    def need(role: str, found: int | None, hint: str) -> int:
        if role in roles:
            return roles[role]
        if found is None:
            raise JointMapError(
                f"{where}: no joint looks like the {role.replace('_', ' ')} ({hint}); joints: "
                f"{', '.join(names)}; name it in --joint-map FILE ({{\"{role}\": \"...\"}})")
        roles[role] = found
        return found

    for side in ("left", "right"):
        wrist = need(f"{side}_wrist", by_name("wrist", side), "a 'hand' or 'wrist' joint")
        ankle = need(f"{side}_ankle", by_name("ankle", side), "an 'ankle' or 'foot' joint")
        del wrist, ankle
    pelvis = _lca(parents, roles["left_ankle"], roles["right_ankle"])
    chest = _lca(parents, roles["left_wrist"], roles["right_wrist"])
    head = by_name("head", None)
    if head is None and "head" not in roles:  # Rigify: spine.006; the deepest unsided joint
        arms = {j for w in ("left_wrist", "right_wrist") for j in
                [roles[w]] + _ancestors(parents, roles[w])}
        cands = [j for j in range(len(names)) if j not in arms and parsed[j][0] is None
                 and chest in _ancestors(parents, j)]
        head = max(cands, key=lambda j: len(_ancestors(parents, j)), default=None)
    need("head", head, "a 'head' joint")
    need("pelvis", pelvis, "where the legs meet")
    need("chest", chest, "where the arms meet")
    if roles["chest"] == roles["pelvis"] or roles["pelvis"] not in _ancestors(
            parents, roles["chest"]):
        raise JointMapError(f"{where}: the arms ({names[roles['chest']]}) do not hang off a "
                            f"spine above the legs' joint ({names[roles['pelvis']]})")
    if roles["chest"] not in _ancestors(parents, roles["head"]):
        raise JointMapError(f"{where}: the head {names[roles['head']]} is not above the joint "
                            f"where the arms meet ({names[roles['chest']]})")
    neck_path = [j for j in reversed(_ancestors(parents, roles["head"]))
                 if roles["chest"] in _ancestors(parents, j)]
    if "neck" not in roles:
        neck = by_name("neck", None, neck_path) or (neck_path[0] if neck_path else None)
        if neck is not None:
            roles["neck"] = neck

    def limb(side: str, end_role: str, mid_part: str, top_part: str, base_part: str,
             stop: int) -> None:
        chain = [j for j in _ancestors(parents, roles[f"{side}_{end_role}"])]
        chain = chain[: chain.index(stop)] if stop in chain else chain
        chain = [j for j in chain if not _is_twist(parsed[j][1])]
        mid_role, top_role, base_role = (f"{side}_{p}" for p in _ROLE_OF[end_role])
        mid = roles.get(mid_role, by_name(mid_part, side, chain))
        if mid is None and chain:
            mid = chain[0]
        mid = need(mid_role, mid, f"the joint above the {end_role}")
        upper = [j for j in chain if j in _ancestors(parents, mid)]
        top = roles.get(top_role, by_name(top_part, side, upper))
        if top is None and upper:
            top = upper[0]
        top = need(top_role, top, f"the joint above the {mid_role.split('_')[1]}")
        above = [j for j in upper if j in _ancestors(parents, top)]
        if base_role not in roles and above:
            base = by_name(base_part, side, above)
            roles[base_role] = base if base is not None else above[0]

    for side in ("left", "right"):
        limb(side, "wrist", "elbow", "shoulder", "collar", roles["chest"])
        limb(side, "ankle", "knee", "hip", "hip", roles["pelvis"])
        roles.pop(f"{side}_hip_base", None)
        if f"{side}_foot" not in roles:
            kids = [j for j, p in enumerate(parents) if p == roles[f"{side}_ankle"]]
            kids = [j for j in kids if not _is_twist(parsed[j][1])]
            toe = by_name("foot", side, kids) or (kids[0] if kids else None)
            if toe is not None:
                roles[f"{side}_foot"] = toe
    missing = [r for r in ROLES if r not in roles and r not in OPTIONAL]
    if missing:
        raise JointMapError(f"{where}: no joint for {', '.join(missing)}")
    used = [j for r, j in roles.items()]
    if len(set(used)) != len(used):
        dup = sorted({names[j] for j in used if used.count(j) > 1})
        raise JointMapError(f"{where}: joint(s) {', '.join(dup)} found for two parts; name the "
                            "parts in --joint-map FILE")
    return {r: roles[r] for r in ROLES if r in roles}


# end role -> (middle, top, base) roles of a limb (a leg's base is the CMU-style hip joint,
# which has no SMPL part: dropped)
_ROLE_OF = {"wrist": ("elbow", "shoulder", "collar"), "ankle": ("knee", "hip", "hip_base")}
