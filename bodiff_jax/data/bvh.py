"""Reading BVH files as they come from motion-capture tools, into one world: Z up, metres.

A BVH file declares a joint tree (``OFFSET`` and ``CHANNELS`` per joint) and then one row of
channel values a frame. Real files differ in every way the format allows; :func:`load_bvh`
settles each of them from the file itself and says what it decided (``BvhScene.notes``):

* position channels on any joint: either absolute local translations that replace the joint's
  OFFSET (many exporters write them on every joint, equal to the OFFSET where the bone does not
  stretch) or displacements added to it (the root of the original BVH definition). Decided for
  the whole file by the joints whose channels sit nearer their OFFSET than zero, see
  :func:`position_mode`.
* rotation channels in any of the six Euler orders, per joint, composed in the order listed:
  ``Zrotation Xrotation Yrotation`` is R = Rz Rx Ry acting on column vectors (degrees).
* units: the distance from the head down the spine and one leg to the ankle, compared with a
  person's (about 1.5 m for that path): metres, centimetres, millimetres, inches, decimetres or
  feet, whichever puts it between 0.7 and 2.6 m (``--scale`` overrides).
* the up axis: the signed coordinate axis along which the head stands above the ankles on
  average over the take; the world is turned so that it becomes +Z (the training world).
* the floor: the whole take is moved so that its lowest foot joints rest at z = 0, and its
  first frame's hips stand above the origin.

A file that cannot be placed (no joint that looks like a head, a skeleton 40 m tall, a head
that is not above the feet) raises :class:`BvhError` naming the file and what is missing.
Joints are found by name in the common rigs (see :mod:`bodiff_jax.data.bvh_rigs`).
"""

from __future__ import annotations

import dataclasses
import os
import re
from collections.abc import Mapping, Sequence

import numpy as np

from bodiff_jax.data import bvh_rigs
from bodiff_jax.geometry import geometry_np as gnp
from bodiff_jax.geometry.geometry_np import rot_axis

_AXES = {"X": 0, "Y": 1, "Z": 2}
# Head-to-ankle path length of a standing adult (the SMPL default skeleton: 1.56 m).
PERSON_PATH_M = 1.56
PLAUSIBLE_PATH_M = (0.7, 2.6)
UNITS: dict[str, float] = {"m": 1.0, "cm": 0.01, "mm": 0.001, "in": 0.0254, "dm": 0.1,
                           "ft": 0.3048}
MIN_FPS, MAX_FPS = 10.0, 480.0


class BvhError(ValueError):
    """A BVH file that cannot be read or placed; the message names the file and the reason."""

    def __init__(self, path: str | os.PathLike, reason: str):
        self.path = str(path)
        self.reason = reason
        super().__init__(f"{self.path}: {reason}")


@dataclasses.dataclass(frozen=True)
class BvhFile:
    """The parsed file, as written (file units, file axes).

    names, parents: the joints in file order (parent < child; -1 for the root).
    offsets: (J, 3) OFFSET of each joint. end_sites: joint -> (3,) OFFSET of its first End Site.
    channels: per joint, the channel names as written ("Xposition", "Zrotation", ...).
    motion: (T, C) channel values, in the order of the joints and their channels.
    frame_time: seconds between frames.
    """

    path: str
    names: tuple[str, ...]
    parents: tuple[int, ...]
    offsets: np.ndarray
    end_sites: Mapping[int, np.ndarray]
    channels: tuple[tuple[str, ...], ...]
    motion: np.ndarray
    frame_time: float

    @property
    def num_frames(self) -> int:
        return int(self.motion.shape[0])

    @property
    def fps(self) -> float:
        """1 / Frame Time, snapped to a whole rate when the file rounded it (0.0333333 s is 30
        fps, not 30.000003: a grid of 60 fps must not lose its last frame to the rounding)."""
        fps = 1.0 / self.frame_time
        whole = round(fps)
        return float(whole) if whole and abs(fps - whole) < 2e-4 * fps else fps

    def columns(self, joint: int) -> range:
        start = sum(len(c) for c in self.channels[:joint])
        return range(start, start + len(self.channels[joint]))


def parse_bvh(path: str | os.PathLike, text: str | None = None) -> BvhFile:
    """Parse a BVH file (or its ``text``) -> :class:`BvhFile`; :class:`BvhError` if malformed."""
    path = os.fspath(path)
    if text is None:
        try:
            with open(path, encoding="utf-8", errors="replace") as f:
                text = f.read()
        except OSError as err:
            raise BvhError(path, f"cannot read ({err.strerror or err})") from err
    head, sep, body = text.partition("MOTION")
    if not sep:
        raise BvhError(path, "no MOTION section before the end of file (not a BVH file, or "
                             "truncated)")
    tokens = head.replace("{", " { ").replace("}", " } ").split()
    if not tokens or tokens[0] != "HIERARCHY":
        raise BvhError(path, "does not start with HIERARCHY (not a BVH file)")
    names: list[str] = []
    parents: list[int] = []
    offsets: list[list[float]] = []
    channels: list[tuple[str, ...]] = []
    end_sites: dict[int, np.ndarray] = {}
    stack: list[int] = []  # open joints; -2 marks an End Site block
    pos = 1

    def take(what: str) -> str:
        nonlocal pos
        if pos >= len(tokens):
            raise BvhError(path, f"HIERARCHY ends early (expected {what})")
        pos += 1
        return tokens[pos - 1]

    def number(what: str) -> float:
        word = take(what)
        try:
            value = float(word)
        except ValueError:
            raise BvhError(path, f"{what}: {word!r} is not a number") from None
        if not np.isfinite(value):
            raise BvhError(path, f"{what}: {word!r} is not finite")
        return value

    while pos < len(tokens):
        word = take("a joint")
        if word in ("ROOT", "JOINT"):
            if (word == "ROOT") != (not stack) or (stack and stack[-1] == -2):
                raise BvhError(path, f"{word} at the wrong place (token {pos})")
            if word == "ROOT" and names:
                raise BvhError(path, "more than one ROOT: only one skeleton a file is supported")
            name = take("a joint name")
            if take("'{'") != "{" or take("OFFSET") != "OFFSET":
                raise BvhError(path, f"joint {name}: expected '{{ OFFSET'")
            offsets.append([number(f"joint {name} OFFSET") for _ in range(3)])
            chans: tuple[str, ...] = ()
            if pos < len(tokens) and tokens[pos] == "CHANNELS":
                take("CHANNELS")
                count = int(number(f"joint {name} CHANNELS count"))
                chans = tuple(take(f"joint {name} channel") for _ in range(count))
                for ch in chans:
                    if len(ch) != 9 or ch[0].upper() not in _AXES or ch[1:].lower() not in (
                            "position", "rotation"):
                        raise BvhError(path, f"joint {name}: unknown channel {ch!r}")
            names.append(name)
            parents.append(stack[-1] if stack else -1)
            channels.append(chans)
            stack.append(len(names) - 1)
        elif word == "End":
            if not stack or stack[-1] < 0:
                raise BvhError(path, f"End Site outside a joint (token {pos})")
            take("Site")
            if take("'{'") != "{" or take("OFFSET") != "OFFSET":
                raise BvhError(path, f"End Site of {names[stack[-1]]}: expected '{{ OFFSET'")
            site = np.array([number("End Site OFFSET") for _ in range(3)])
            end_sites.setdefault(stack[-1], site)
            stack.append(-2)
        elif word == "}":
            if not stack:
                raise BvhError(path, f"unbalanced '}}' (token {pos})")
            stack.pop()
        else:
            raise BvhError(path, f"unexpected {word!r} in HIERARCHY (token {pos})")
    if stack:
        raise BvhError(path, "HIERARCHY has unclosed '{'")
    if not names:
        raise BvhError(path, "no joints in HIERARCHY")
    m = re.match(r"\s*Frames:\s*(\S+)\s*Frame\s+Time:\s*(\S+)", body)
    if m is None:
        raise BvhError(path, "MOTION: expected 'Frames: N' and 'Frame Time: S'")
    try:
        num_frames, frame_time = int(m.group(1)), float(m.group(2))
    except ValueError:
        raise BvhError(path, f"MOTION: bad Frames {m.group(1)!r} / Frame Time "
                             f"{m.group(2)!r}") from None
    if not (np.isfinite(frame_time) and frame_time > 0):
        raise BvhError(path, f"Frame Time {frame_time!r} must be > 0")
    total = sum(len(c) for c in channels)
    try:
        values = np.array(body[m.end():].split(), dtype=np.float64)
    except ValueError as err:
        raise BvhError(path, f"MOTION: a value is not a number ({err})") from None
    if values.size < num_frames * total or (total and values.size % total):
        got = values.size / total if total else 0
        raise BvhError(path, f"MOTION has {values.size} values = {got:g} frames of {total} "
                             f"channels, the header says {num_frames} frames (truncated?)")
    motion = values[: num_frames * total].reshape(num_frames, total)
    bad = ~np.isfinite(motion)
    if bad.any():
        frame, col = np.argwhere(bad)[0]
        raise BvhError(path, f"MOTION frame {frame}: value {col} is {motion[frame, col]}")
    return BvhFile(path=path, names=tuple(names), parents=tuple(parents),
                   offsets=np.asarray(offsets, np.float64), end_sites=end_sites,
                   channels=tuple(channels), motion=motion, frame_time=frame_time)


# ----------------------------------------------------------------------------- channels


def euler_matrices(angles_deg: np.ndarray, order: str) -> np.ndarray:
    """(..., 3) degrees about the axes of ``order`` (e.g. "ZXY") -> R = R_0 R_1 R_2."""
    a = np.radians(np.asarray(angles_deg, np.float64))
    r = rot_axis(_AXES[order[0]], a[..., 0])
    for k in (1, 2):
        r = r @ rot_axis(_AXES[order[k]], a[..., k])
    return r


def _position_columns(bvh: BvhFile, joint: int) -> list[int] | None:
    cols = bvh.columns(joint)
    found = {ch[0].upper(): c for ch, c in zip(bvh.channels[joint], cols)
             if ch[1:].lower() == "position"}
    if not found:
        return None
    return [found.get(a, -1) for a in "XYZ"]


def _positions(bvh: BvhFile, joint: int, cols: list[int]) -> np.ndarray:
    out = np.zeros((bvh.num_frames, 3))
    for a, c in enumerate(cols):
        if c >= 0:
            out[:, a] = bvh.motion[:, c]
    return out


def position_mode(bvh: BvhFile) -> str:
    """"absolute" (position channels replace the OFFSET) or "additive" (added to it).

    Each joint with position channels and a non-zero OFFSET votes: absolute when its channels
    lie nearer its OFFSET than zero (median over frames, summed over the axes). The file's
    joints share one convention, so the majority decides; with no vote (no position channels,
    or OFFSETs of zero) it does not matter and "additive" is returned."""
    votes = 0
    for j in range(len(bvh.names)):
        cols = _position_columns(bvh, j)
        off = bvh.offsets[j]
        if cols is None or not np.any(np.abs(off) > 1e-9):
            continue
        p = _positions(bvh, j, cols)
        near_offset = float(np.sum(np.median(np.abs(p - off), axis=0)))
        near_zero = float(np.sum(np.median(np.abs(p), axis=0)))
        if abs(near_offset - near_zero) > 1e-9:
            votes += 1 if near_offset < near_zero else -1
    return "absolute" if votes > 0 else "additive"


def local_motion(bvh: BvhFile, mode: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Local rotations (T, J, 3, 3) and translations (T, J, 3) of every joint (file units)."""
    mode = position_mode(bvh) if mode is None else mode
    t, nj = bvh.num_frames, len(bvh.names)
    rot = np.broadcast_to(np.eye(3), (t, nj, 3, 3)).copy()
    trans = np.broadcast_to(bvh.offsets, (t, nj, 3)).copy()
    for j in range(nj):
        cols = bvh.columns(j)
        order = "".join(ch[0].upper() for ch in bvh.channels[j] if ch[1:].lower() == "rotation")
        if order:
            if sorted(order) != ["X", "Y", "Z"]:
                raise BvhError(bvh.path, f"joint {bvh.names[j]}: rotation channels {order} (need "
                                         "one of each X, Y, Z)")
            rc = [c for ch, c in zip(bvh.channels[j], cols) if ch[1:].lower() == "rotation"]
            rot[:, j] = euler_matrices(bvh.motion[:, rc], order)
        pc = _position_columns(bvh, j)
        if pc is not None:
            p = _positions(bvh, j, pc)
            if mode == "absolute":
                keep = np.array([c < 0 for c in pc])  # an axis without a channel keeps OFFSET
                trans[:, j] = np.where(keep, bvh.offsets[j], p)
            else:
                trans[:, j] = bvh.offsets[j] + p
    return rot, trans


def resample_local(local_rot: np.ndarray, local_trans: np.ndarray, fps: float,
                   target_fps: float) -> tuple[np.ndarray, np.ndarray]:
    """The file's own joint motion on a target_fps grid: every joint's local rotation by
    slerp, its local translation linearly (the frames the source skeleton would have
    passed through), at times i / target_fps within the take. A whole multiple of the
    target is taken at a stride (120 -> 60 fps: every second frame)."""
    n = local_rot.shape[0]
    stride = round(fps / target_fps)
    if stride >= 1 and abs(fps - stride * target_fps) < 1e-3:
        return local_rot[::stride].copy(), local_trans[::stride].copy()
    m = int(np.floor((n - 1) * target_fps / fps + 1e-9)) + 1
    src = np.arange(m) * (fps / target_fps)
    lo = np.minimum(np.floor(src).astype(np.int64), n - 2)
    frac = (src - lo)[:, None]  # (M, 1)
    q = gnp.matrix_to_quaternion(local_rot)  # (N, J, 4)
    rot = gnp.quaternion_to_matrix(gnp.quaternion_slerp(q[lo], q[lo + 1], frac))
    trans = (1.0 - frac[..., None]) * local_trans[lo] + frac[..., None] * local_trans[lo + 1]
    return rot, trans


def world_motion(local_rot: np.ndarray, local_trans: np.ndarray,
                 parents: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
    """Forward kinematics: (T, J, 3, 3), (T, J, 3) local -> world rotations and positions."""
    g = np.empty_like(local_rot)
    p = np.empty_like(local_trans)
    for j, par in enumerate(parents):
        if par < 0:
            g[:, j], p[:, j] = local_rot[:, j], local_trans[:, j]
        else:
            g[:, j] = g[:, par] @ local_rot[:, j]
            p[:, j] = p[:, par] + np.einsum("tij,tj->ti", g[:, par], local_trans[:, j])
    return g, p


# ----------------------------------------------------------------------------- placement


def path_between(parents: Sequence[int], a: int, b: int) -> list[int]:
    """Joints on the tree path from a to b, both included."""
    up_a, j = [], a
    while j >= 0:
        up_a.append(j)
        j = parents[j]
    up_b, j = [], b
    while j not in up_a:
        up_b.append(j)
        j = parents[j]
        if j < 0:
            raise ValueError(f"joints {a} and {b} are not in one tree")
    return up_a[: up_a.index(j) + 1] + up_b[::-1]


def choose_unit(path_length: float, where: str) -> tuple[str, float]:
    """(unit name, metres a file unit) that makes a head-to-ankle path of ``path_length`` file
    units a person's (:data:`PLAUSIBLE_PATH_M`), the one nearest :data:`PERSON_PATH_M`."""
    lo, hi = PLAUSIBLE_PATH_M
    fits = [(abs(np.log(path_length * s / PERSON_PATH_M)), u, s) for u, s in UNITS.items()
            if lo <= path_length * s <= hi]
    if not fits:
        tried = ", ".join(f"{path_length * s:.3g} m in {u}" for u, s in UNITS.items())
        raise BvhError(where, f"the skeleton's head-to-ankle path is {path_length:.4g} file "
                              f"units: no unit makes it a person's ({tried}); give --scale")
    _, unit, scale = min(fits)
    return unit, scale


def up_rotation(up: np.ndarray) -> tuple[np.ndarray, str]:
    """The rotation that turns the signed coordinate axis nearest ``up`` (3,) to +Z, and its
    name ("+Y", ...)."""
    axis = int(np.argmax(np.abs(up)))
    sign = 1.0 if up[axis] >= 0 else -1.0
    name = ("+" if sign > 0 else "-") + "XYZ"[axis]
    rots = {
        "+Z": np.eye(3),
        "-Z": np.diag([1.0, -1.0, -1.0]),
        "+Y": np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]]),  # (x, y, z) -> (x, -z, y)
        "-Y": np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]]),
        "+X": np.array([[0, 0, -1.0], [0, 1.0, 0], [1.0, 0, 0]]),
        "-X": np.array([[0, 0, 1.0], [0, 1.0, 0], [-1.0, 0, 0]]),
    }
    return rots[name], name


@dataclasses.dataclass(frozen=True)
class BvhScene:
    """A BVH take in the training world: Z up, metres, feet on the floor z = 0.

    rotations: (T, J, 3, 3) world rotation of every joint (the file's rest frames, turned).
    positions: (T, J, 3) world position of every joint, metres.
    rest_positions: (J, 3) the joints at the file's rest pose (every rotation zero), in the
      same world (feet of the rest pose on the floor); rest_turn: (3, 3) the world rotation of
      every joint frame at rest (the file's axes turned to Z up).
    path_m: the head-to-ankle path length, metres.
    fps: the scene's frame rate (target_fps when resampled); source_fps / source_frames: the
      file's.
    roles: SMPL-side role -> joint index (see :func:`bodiff_jax.data.bvh_rigs.find_roles`).
    notes: what was decided and why (units, up axis, position channels, joints).
    """

    path: str
    names: tuple[str, ...]
    parents: tuple[int, ...]
    rotations: np.ndarray
    positions: np.ndarray
    rest_positions: np.ndarray
    rest_turn: np.ndarray
    path_m: float
    fps: float
    source_fps: float
    source_frames: int
    roles: Mapping[str, int]
    unit: str
    scale: float
    up: str
    mode: str
    notes: tuple[str, ...]


def load_bvh(path: str | os.PathLike, *, scale: float | None = None, up: str = "auto",
             joint_map: Mapping[str, str] | None = None, text: str | None = None,
             target_fps: float | None = None) -> BvhScene:
    """A BVH file -> :class:`BvhScene` (see the module docstring for what is decided).

    scale: metres a file unit (None: from the skeleton's size). up: "auto", or the file's up
    axis "+Y" / "y", "+Z" / "z", "-X", ... joint_map: role -> joint name for joints the name
    rules do not find (roles: :data:`bodiff_jax.data.bvh_rigs.ROLES`). target_fps: resample
    the file's joint motion to this rate first (:func:`resample_local`; None: as it is).
    """
    bvh = parse_bvh(path, text)
    where = bvh.path
    if not MIN_FPS <= bvh.fps <= MAX_FPS:
        raise BvhError(where, f"Frame Time {bvh.frame_time:g} s = {bvh.fps:.4g} fps, outside "
                              f"{MIN_FPS:g}-{MAX_FPS:g} fps")
    if bvh.num_frames < 2:
        raise BvhError(where, f"{bvh.num_frames} frame(s); need at least 2")
    roles = bvh_rigs.find_roles(bvh.names, bvh.parents, joint_map=joint_map, where=where)
    mode = position_mode(bvh)
    local_rot, local_trans = local_motion(bvh, mode)
    fps = bvh.fps
    if target_fps is not None and abs(target_fps - fps) > 1e-6:
        local_rot, local_trans = resample_local(local_rot, local_trans, fps, target_fps)
        fps = float(target_fps)
    rot, pos = world_motion(local_rot, local_trans, bvh.parents)
    # units: head -> ankle path length, measured on the first frame's bone lengths
    path_j = path_between(bvh.parents, roles["head"], roles["left_ankle"])
    lengths = np.linalg.norm(local_trans[0], axis=-1)
    top = path_j.index(min(path_j, key=lambda j: _depth(bvh.parents, j)))
    length = float(sum(lengths[j] for i, j in enumerate(path_j) if i != top))
    if scale is None:
        unit, scale = choose_unit(length, where)
    else:
        if not (np.isfinite(scale) and scale > 0):
            raise BvhError(where, f"--scale must be > 0, got {scale}")
        unit = f"x{scale:g} m"
        lo, hi = PLAUSIBLE_PATH_M
        if not lo <= length * scale <= hi:
            raise BvhError(where, f"with --scale {scale:g} the head-to-ankle path is "
                                  f"{length * scale:.3g} m, not a person's ({lo}-{hi} m)")
    pos = pos * scale
    ankles = 0.5 * (pos[:, roles["left_ankle"]] + pos[:, roles["right_ankle"]])
    rise = (pos[:, roles["head"]] - ankles).mean(axis=0)
    if up == "auto":
        if np.max(np.abs(rise)) < 0.6 * np.linalg.norm(rise) or np.linalg.norm(rise) < 0.3:
            raise BvhError(where, f"cannot tell the up axis: the head stands {rise.round(2)} m "
                                  "from the ankles on average; give --up")
        turn, up_name = up_rotation(rise)
    else:
        spelled = up.strip().upper()
        spelled = spelled if spelled[:1] in "+-" else "+" + spelled
        if spelled not in ("+X", "-X", "+Y", "-Y", "+Z", "-Z"):
            raise BvhError(where, f"--up {up!r}: use auto, x, y, z, -x, -y or -z")
        vec = np.zeros(3)
        vec["XYZ".index(spelled[1])] = 1.0 if spelled[0] == "+" else -1.0
        turn, up_name = up_rotation(vec)
        if float(rise @ vec) <= 0:
            raise BvhError(where, f"--up {up}: the head is not above the ankles along it "
                                  f"(head - ankles {rise.round(2)} m)")
    rot = np.einsum("ij,tkjl->tkil", turn, rot)
    pos = pos @ turn.T
    feet = [roles[r] for r in ("left_ankle", "right_ankle", "left_foot", "right_foot")
            if r in roles]
    floor = float(np.percentile(pos[:, feet, 2].min(axis=1), 5))
    start = pos[0, roles["pelvis"]]
    pos = pos - np.array([start[0], start[1], floor])
    _, rest = world_motion(np.broadcast_to(np.eye(3), (1, len(bvh.names), 3, 3)),
                           bvh.offsets[None], bvh.parents)
    rest = (rest[0] * scale) @ turn.T
    rest = rest - np.array([rest[roles["pelvis"], 0], rest[roles["pelvis"], 1],
                            rest[feet, 2].min()])
    notes = (
        f"units {unit} (head-to-ankle path {length * scale:.2f} m)",
        f"up axis {up_name}" + (" (from the head above the ankles)" if up == "auto" else ""),
        f"position channels {mode}" if any(_position_columns(bvh, j) for j in
                                           range(len(bvh.names))) else "no position channels",
        f"{bvh.fps:g} fps, {bvh.num_frames} frames",
        "joints " + ", ".join(f"{r}={bvh.names[j]}" for r, j in roles.items()),
    )
    return BvhScene(path=where, names=bvh.names, parents=bvh.parents, rotations=rot,
                    positions=pos, rest_positions=rest, rest_turn=turn,
                    path_m=length * scale, fps=fps, source_fps=bvh.fps,
                    source_frames=bvh.num_frames, roles=dict(roles), unit=unit, scale=scale,
                    up=up_name, mode=mode, notes=notes)


def _depth(parents: Sequence[int], j: int) -> int:
    d = 0
    while parents[j] >= 0:
        j = parents[j]
        d += 1
    return d
