"""Activity plan of the synthetic motion generator (private).

A sequence is a chain of activity segments (idle, walk, run, ...) joined by smooth blends;
each segment carries its parameters (speeds, paths, event timings), from which
`channels` builds the per-frame control channels. A per-sequence `Style` varies tempo,
posture, arm swing and gait details. The easing curves and smooth noise all three modules use
are here too. Everything is drawn
from one `numpy.random.Generator`, so a sequence is a pure function of its seed.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

ACTIVITIES: tuple[str, ...] = (
    "idle",
    "walk",
    "run",
    "side_step",
    "backward",
    "crouch",
    "reach",
    "wave",
    "look_around",
    "pick_up",
    "jump",
    # generator version 2: what VR users do beyond walking (appended: old indices keep)
    "turn",
    "sit_stand",
    "kneel",
    "lunge",
    "gesture",
)
ACT = {name: i for i, name in enumerate(ACTIVITIES)}
LOCOMOTION = frozenset({ACT["walk"], ACT["run"], ACT["side_step"], ACT["backward"]})
# activities that start from a quiet stance on both feet (a calm idle is put in before them
# when the previous segment moves): take-off, sitting down, a lunge or kneel step
STILL_START = frozenset({ACT["jump"], ACT["sit_stand"], ACT["kneel"], ACT["lunge"]})
GRAVITY = 9.81

# segment durations in seconds (jump, sit_stand, kneel, lunge: computed from their own
# timelines)
_DURATION = {
    "idle": (1.5, 3.5), "walk": (2.5, 5.5), "run": (2.0, 4.0), "side_step": (1.5, 3.0),
    "backward": (1.5, 3.0), "crouch": (2.2, 3.8), "reach": (2.0, 4.0), "wave": (1.8, 3.2),
    "look_around": (2.0, 4.0), "pick_up": (2.4, 3.8), "turn": (1.6, 3.2),
    "gesture": (2.5, 5.0),
}  # fmt: skip


def minjerk(x):
    """Minimum-jerk ease 10x^3 - 15x^4 + 6x^5 on [0, 1], clamped outside."""
    x = np.clip(x, 0.0, 1.0)
    return x * x * x * (10.0 + x * (-15.0 + 6.0 * x))


def minjerk_rate(x):
    """d/dx of `minjerk` (zero outside [0, 1])."""
    inside = (x > 0.0) & (x < 1.0)
    x = np.clip(x, 0.0, 1.0)
    return np.where(inside, 30.0 * x * x * (1.0 - x) ** 2, 0.0)


def smoothstep(x):
    """3x^2 - 2x^3 of x clipped to [0, 1], elementwise (any shape)."""
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def envelope(t, t0, t1, rise, fall):
    """(N,) 0 -> 1 over [t0, t0 + rise], 1, then 1 -> 0 over [t1 - fall, t1] (min-jerk)."""
    return minjerk((t - t0) / max(rise, 1e-6)) * minjerk((t1 - t) / max(fall, 1e-6))


def keyframes(t, times, values):
    """(N,) or (N, D) piecewise min-jerk interpolation through (times[i], values[i])."""
    values = np.asarray(values, dtype=np.float64)
    out = np.broadcast_to(values[0], t.shape + values.shape[1:]).copy()
    for i in range(1, len(times)):
        w = minjerk((t - times[i - 1]) / max(times[i] - times[i - 1], 1e-6))
        w = w.reshape(w.shape + (1,) * (values.ndim - 1))
        out = out + w * (values[i] - values[i - 1])
    return out


def hermite(s, p0, m0, p1, m1, duration):
    """Cubic Hermite on s in [0, 1] (clamped) with end slopes m0, m1 per second."""
    s = np.clip(s, 0.0, 1.0)
    s2, s3 = s * s, s * s * s
    return (
        (2 * s3 - 3 * s2 + 1) * p0
        + (s3 - 2 * s2 + s) * duration * m0
        + (-2 * s3 + 3 * s2) * p1
        + (s3 - s2) * duration * m1
    )


def smooth_noise(rng, t, amp, f_lo, f_hi, n=3):
    """(N,) sum of n random sinusoids with frequencies in [f_lo, f_hi] Hz, RMS about amp."""
    f = rng.uniform(f_lo, f_hi, n)
    ph = rng.uniform(0.0, 2 * np.pi, n)
    a = rng.uniform(0.5, 1.0, n)
    a = a * amp * math.sqrt(2.0) / np.sqrt(np.sum(a * a))
    return np.sum(a[:, None] * np.sin(2 * np.pi * f[:, None] * t[None] + ph[:, None]), axis=0)


@dataclasses.dataclass(frozen=True)
class Style:
    """Per-sequence variation of body, tempo, posture and arm swing (drawn once)."""

    tempo: float  # cadence multiplier
    arm_amp: float  # shoulder swing amplitude (rad) at 1.3 m/s
    arm_phase: float  # arm-vs-leg phase offset (cycles)
    arm_asym: float  # left / right swing ratio
    elbow: float  # elbow bend while walking (rad)
    run_elbow: float  # elbow bend while running (rad)
    abduct: float  # arm abduction at rest (rad)
    lean: float  # forward torso lean (rad)
    head_pitch: float  # gaze pitch, + = down (rad)
    width: float  # stance width scale
    toe_out: float  # foot yaw out (rad)
    knee_drop: float  # standing pelvis lowering (m): soft knees
    bob: float  # walking vertical bob amplitude (m)
    run_bob: float  # running vertical oscillation (m)
    lat_sway: float  # walking lateral pelvis sway (m)
    pelvis_yaw: float  # walking pelvis rotation amplitude (rad)
    thorax_yaw: float  # walking thorax counter-rotation amplitude (rad)
    pelvis_roll: float  # walking pelvic obliquity (rad)
    clearance: float  # swing foot clearance (m)
    kick: float  # extra running swing height (m)
    heel_off: float  # push-off heel lift (rad)
    squat: float  # 0 = stoop (bend at the hips), 1 = squat (bend at the knees)
    droop: float  # collar droop (rad)
    step_thr: float  # idle: distance of a foot from its rest spot that triggers a step (m)
    idle_sway: float  # idle pelvis sway (m)
    pole: float  # elbow pole outward bias
    wrist: tuple[float, float, float]  # base wrist rotation (rad)


def sample_style(rng: np.random.Generator) -> Style:
    """A per-sequence Style (tempo, amplitudes, posture, arm swing) drawn from rng."""
    u = rng.uniform
    return Style(
        tempo=u(0.9, 1.1), arm_amp=u(0.12, 0.4), arm_phase=u(-0.15, 0.15),
        arm_asym=u(0.75, 1.25), elbow=u(0.1, 0.5), run_elbow=u(1.1, 1.7), abduct=u(0.1, 0.25),
        lean=u(-0.03, 0.1), head_pitch=u(-0.05, 0.2), width=u(0.75, 1.2), toe_out=u(0.0, 0.25),
        knee_drop=u(0.004, 0.025), bob=u(0.005, 0.02), run_bob=u(0.02, 0.05),
        lat_sway=u(0.01, 0.035), pelvis_yaw=u(0.02, 0.09), thorax_yaw=u(0.02, 0.08),
        pelvis_roll=u(0.02, 0.06), clearance=u(0.05, 0.09), kick=u(0.05, 0.15),
        heel_off=u(0.2, 0.45), squat=u(0.0, 1.0), droop=u(-0.08, 0.08), step_thr=u(0.08, 0.14),
        idle_sway=u(0.004, 0.015), pole=u(0.5, 0.9),
        wrist=(u(-0.2, 0.2), u(-0.2, 0.2), u(-0.15, 0.15)),
    )  # fmt: skip


@dataclasses.dataclass
class Segment:
    act: int
    t0: float  # seconds
    t1: float
    params: dict


def _pick(rng, weights, exclude=()):
    w = np.array(weights, dtype=np.float64)
    for i in exclude:
        w[i] = 0.0
    if w.sum() <= 0:
        w = np.array(weights, dtype=np.float64)
    return int(rng.choice(len(w), p=w / w.sum()))


def sample_plan(rng, duration: float, weights, config) -> list[Segment]:
    """Chain of segments covering [0, duration] seconds."""
    segs: list[Segment] = []
    t = 0.0
    prev = -1
    first = getattr(config, "first_activity", None)
    while t < duration:
        exclude = [] if prev in LOCOMOTION or prev < 0 else [prev]
        act = _pick(rng, weights, exclude)
        if prev < 0 and first is not None:
            act = ACT[first]
        if act in STILL_START and (prev in LOCOMOTION or prev < 0 or prev == ACT["turn"]):
            # a jump takes off from a quiet stance: stand a moment first
            segs.append(Segment(ACT["idle"], t, t + rng.uniform(0.8, 1.3), {}))
            segs[-1].params = _params(rng, ACT["idle"], segs[-1], config, calm=True)
            t = segs[-1].t1
        seg = Segment(act, t, t, {})
        if act == ACT["jump"]:
            seg.params = _jump_params(rng, t)
            seg.t1 = t + seg.params["duration"]
        elif act in (ACT["sit_stand"], ACT["kneel"], ACT["lunge"]):
            seg.params = _params(rng, act, seg, config)  # its timeline sets seg.t1
        else:
            lo, hi = _DURATION[ACTIVITIES[act]]
            seg.t1 = t + rng.uniform(lo, hi)
            seg.params = _params(rng, act, seg, config)
        segs.append(seg)
        t, prev = seg.t1, act
    return segs


def _turn(rng, seg, angle_range, rate_range):
    angle = rng.uniform(*angle_range) * rng.choice([-1.0, 1.0])
    dur = min(abs(angle) / rng.uniform(*rate_range), 0.8 * (seg.t1 - seg.t0))
    start = seg.t0 + rng.uniform(0.1, max(0.1, seg.t1 - seg.t0 - dur - 0.1))
    return {"kind": "turn", "angle": angle, "start": start, "dur": max(dur, 0.3)}


def _path(rng, seg, act):
    r = rng.uniform()
    if act == ACT["walk"]:
        if r < 0.3:
            return {"kind": "curve", "rate": rng.uniform(-0.1, 0.1)}
        if r < 0.6:
            return {"kind": "curve", "rate": rng.uniform(0.2, 0.7) * rng.choice([-1, 1])}
        if r < 0.85:
            return _turn(rng, seg, (0.6, 2.4), (0.7, 1.3))
        return {
            "kind": "slalom",
            "amp": rng.uniform(0.3, 0.7),
            "freq": rng.uniform(0.3, 0.6),
            "phase": rng.uniform(0, 2 * np.pi),
        }
    if act == ACT["run"]:
        if r < 0.4:
            return {"kind": "curve", "rate": rng.uniform(-0.1, 0.1)}
        if r < 0.75:
            return {"kind": "curve", "rate": rng.uniform(0.15, 0.45) * rng.choice([-1, 1])}
        return _turn(rng, seg, (0.4, 1.2), (0.6, 1.0))
    if act == ACT["backward"]:
        return {"kind": "curve", "rate": rng.uniform(-0.3, 0.3)}
    if act == ACT["turn"]:  # on the spot: the feet step round as the heading turns
        return _turn(rng, seg, (1.0, 3.1), (0.8, 1.8))
    if act in (ACT["idle"], ACT["look_around"], ACT["gesture"]) and r < 0.35:
        return _turn(rng, seg, (0.4, 1.6), (0.5, 0.9))
    return {"kind": "curve", "rate": 0.0}


def _reach_targets(rng, n, side, low=False):
    """n targets in the heading frame (x left, y up, z forward) for one arm (side +1 left)."""
    out = []
    for _ in range(n):
        if low:  # on (or just above) the floor in front of the feet
            out.append(
                (side * rng.uniform(0.05, 0.3), rng.uniform(0.1, 0.35), rng.uniform(0.3, 0.55))
            )
        else:
            az = rng.uniform(-0.3, 1.3)  # radians from forward toward this arm's side
            out.append(
                (
                    side * (0.2 + rng.uniform(0.2, 0.6) * math.sin(az)),
                    rng.uniform(0.7, 1.9),
                    max(0.1, rng.uniform(0.25, 0.7) * math.cos(az)),
                )
            )
    return out


def _overlay(rng, seg, kind):
    """An upper-body action over [seg.t0, seg.t1]; kinds: reach, wave, look, hold, pick."""
    dur = seg.t1 - seg.t0
    if kind == "look":
        n = rng.integers(2, 5)
        times = np.sort(rng.uniform(seg.t0 + 0.2, seg.t1 - 0.3, n))
        return {
            "kind": "look",
            "times": times,
            "yaw": rng.uniform(-1.3, 1.3, n),
            "pitch": rng.uniform(-0.3, 0.35, n),
            "move": rng.uniform(0.3, 0.6),
        }
    arms = {0: (0,), 1: (1,), 2: (0, 1)}[int(rng.choice(3, p=[0.4, 0.4, 0.2]))]
    rise = min(rng.uniform(0.5, 0.8), 0.3 * dur)
    start = seg.t0 + rng.uniform(0.05, 0.25) * dur
    end = seg.t1 - rng.uniform(0.05, 0.2) * dur
    ov = {
        "kind": kind,
        "arms": arms,
        "start": start,
        "end": max(end, start + 2 * rise + 0.1),
        "rise": rise,
    }
    if kind == "wave":
        ov.update(
            freq=rng.uniform(1.5, 3.0),
            amp=rng.uniform(0.06, 0.14),
            height=rng.uniform(0.25, 0.45),
            fwd=rng.uniform(0.05, 0.25),
            phase=rng.uniform(0, 2 * np.pi),
        )
    elif kind == "hold":
        ov.update(offset=(rng.uniform(0.1, 0.2), rng.uniform(-0.45, -0.25), rng.uniform(0.25, 0.4)))
    elif kind in ("reach", "pick"):
        n = 1 if kind == "pick" else int(rng.integers(1, 4))
        ov["targets"] = {
            a: _reach_targets(rng, n, 1.0 if a == 0 else -1.0, low=kind == "pick") for a in arms
        }
    elif kind == "gesture":  # VR interaction: hands among points in front of the chest
        n = int(rng.integers(3, 8))
        ov["move"] = rng.uniform(0.3, 0.7)
        ov["targets"] = {a: _gesture_targets(rng, n, 1.0 if a == 0 else -1.0) for a in arms}
    return ov


def _gesture_targets(rng, n, side):
    """n hand targets in the heading frame (x left, y up, z forward) in front of the chest."""
    return [
        (side * rng.uniform(0.05, 0.45), rng.uniform(0.85, 1.5), rng.uniform(0.25, 0.55))
        for _ in range(n)
    ]


def _sub_segment(seg, t0, t1):
    """A stand-in segment over [t0, t1] of seg (for an overlay on part of it)."""
    return Segment(seg.act, t0, t1, {})


def _params(rng, act, seg, config, calm=False):
    name = ACTIVITIES[act]
    p: dict = {
        "v_fwd": 0.0,
        "v_side": 0.0,
        "speed_var": rng.uniform(0.0, 0.08),
        "speed_freq": rng.uniform(0.1, 0.4),
        "speed_phase": rng.uniform(0, 2 * np.pi),
        "arm_gain": rng.uniform(0.3, 1.2),
        "lean": 0.0,
        "overlays": [],
    }
    p["path"] = {"kind": "curve", "rate": 0.0} if calm else _path(rng, seg, act)
    if name == "walk":
        p["v_fwd"] = rng.uniform(*config.walk_speed)
    elif name == "run":
        p["v_fwd"] = rng.uniform(*config.run_speed)
        p["lean"] = rng.uniform(0.05, 0.18)
    elif name == "side_step":
        p["v_side"] = rng.uniform(0.25, 0.55) * rng.choice([-1.0, 1.0])
        p["v_fwd"] = rng.uniform(-0.1, 0.15)
        p["arm_gain"] *= 0.3
    elif name == "backward":
        p["v_fwd"] = -rng.uniform(0.4, 0.9)
        p["lean"] = -rng.uniform(0.0, 0.08)
        p["arm_gain"] *= 0.5
    elif name in ("crouch", "pick_up"):
        down = rng.uniform(0.5, 1.0)
        up = rng.uniform(0.5, 1.0)
        start = seg.t0 + rng.uniform(0.1, 0.3)
        end = max(seg.t1 - rng.uniform(0.1, 0.3), start + down + up + 0.2)
        squat = float(np.clip(rng.normal(0.0, 0.25) + 0.5, 0.0, 1.0))
        if name == "crouch":
            depth, lean = rng.uniform(0.15, 0.45), rng.uniform(0.05, 0.25)
        else:
            depth, lean = rng.uniform(0.25, 0.5), rng.uniform(0.5, 0.9)
        p["crouch"] = {
            "start": start,
            "end": end,
            "down": down,
            "up": up,
            "depth": depth,
            "lean": lean,
            "squat": squat,
            "arms_fwd": rng.uniform(0.0, 1.0),
        }
        if name == "pick_up":  # hands to the floor while down, the gaze with them
            arms = _pick_arms(rng)
            targets = {a: _reach_targets(rng, 1, 1.0 if a == 0 else -1.0, low=True) for a in arms}
            p["overlays"].append(
                {
                    "kind": "pick",
                    "arms": arms,
                    "start": start + 0.2,
                    "end": end - 0.1,
                    "rise": down,
                    "targets": targets,
                }
            )
            p["look_down"] = rng.uniform(0.3, 0.7)
    elif name in ("reach", "wave", "look_around", "gesture"):
        kind = {"reach": "reach", "wave": "wave", "look_around": "look"}.get(name, name)
        p["overlays"].append(_overlay(rng, seg, kind))
    elif name == "turn":
        p["arm_gain"] *= 0.3
    elif name == "sit_stand":
        p["sit"] = _sit_params(rng, seg.t0)
        seg.t1 = seg.t0 + p["sit"]["duration"]
        s = p["sit"]
        if not calm and rng.uniform() < 0.6:  # seated: the arms and head do their own thing
            sub = _sub_segment(seg, s["seated"], s["stand"])
            kind = ("gesture", "look", "reach", "wave")[int(rng.choice(4, p=[0.4, 0.3, 0.2, 0.1]))]
            if sub.t1 - sub.t0 > 1.2:
                p["overlays"].append(_overlay(rng, sub, kind))
    elif name in ("kneel", "lunge"):
        p["lunge"] = _lunge_params(rng, seg.t0, kneel=name == "kneel")
        seg.t1 = seg.t0 + p["lunge"]["duration"]
        q = p["lunge"]
        if name == "kneel" and not calm and rng.uniform() < 0.5:  # kneeling to work low
            sub = _sub_segment(seg, q["low"], q["rise"])
            if sub.t1 - sub.t0 > 1.2:
                kind = ("gesture", "pick", "look")[int(rng.choice(3, p=[0.4, 0.3, 0.3]))]
                p["overlays"].append(_overlay(rng, sub, kind))
    carries = name in ("walk", "side_step", "backward", "idle", "turn") and not calm
    if carries and rng.uniform() < config.overlay_prob:
        kinds = ("wave", "look", "reach", "hold", "gesture")
        kind = kinds[int(rng.choice(5, p=[0.2, 0.3, 0.15, 0.15, 0.2]))]
        p["overlays"].append(_overlay(rng, seg, kind))
    if name == "idle" and rng.uniform() < 0.5:
        p["shift"] = {
            "amp": rng.uniform(0.02, 0.05) * rng.choice([-1, 1]),
            "start": seg.t0 + rng.uniform(0.0, 0.5),
            "rise": rng.uniform(0.6, 1.2),
        }
    return p


def _sit_params(rng, t0):
    """Sit down on an unseen chair, stay seated, stand up: a timeline from t0 (seconds).

    The pelvis goes back over the seat and down to it with the trunk leaning forward (the
    weight stays over the feet until the seat takes it), sits upright, then leans forward
    again before it rises ("nose over toes")."""
    lead, down = rng.uniform(0.3, 0.6), rng.uniform(1.0, 1.6)
    hold, up, tail = rng.uniform(1.5, 4.5), rng.uniform(1.0, 1.6), rng.uniform(0.4, 0.8)
    seated = t0 + lead + down
    stand = seated + hold
    return {
        "start": t0 + lead,
        "seated": seated,
        "stand": stand,
        "up": up,
        "down": down,
        "depth": rng.uniform(0.34, 0.45),  # pelvis drop: seat heights of about 0.42-0.53 m
        "back": rng.uniform(0.18, 0.3),  # pelvis back over the seat
        "lean_move": rng.uniform(0.55, 0.85),  # trunk lean while sitting down / rising
        "lean_seated": rng.uniform(-0.12, 0.12),  # slouch (+) or recline (-)
        "arms_fwd": rng.uniform(0.1, 0.5),  # hands toward the thighs
        "duration": lead + down + hold + up + tail,
    }


def _lunge_params(rng, t0, *, kneel: bool):
    """One foot steps forward, the body sinks (a lunge; kneel: the rear knee to the floor),
    holds, rises and the foot steps back. Timeline from t0 (seconds)."""
    lead, out = rng.uniform(0.5, 0.8), rng.uniform(0.45, 0.75)
    down, up, back = rng.uniform(0.6, 1.1), rng.uniform(0.6, 1.1), rng.uniform(0.45, 0.75)
    hold = rng.uniform(1.2, 3.5) if kneel else rng.uniform(0.3, 1.5)
    tail = rng.uniform(0.3, 0.6)
    out0 = t0 + lead
    sink = out0 + 0.7 * out  # starts sinking as the foot lands
    low = sink + down
    rise = low + hold
    back0 = rise + up - 0.1
    step = rng.uniform(0.75, 0.9) if kneel else rng.uniform(0.55, 0.85)
    return {
        "foot": int(rng.integers(0, 2)),  # the foot that steps forward (0 left, 1 right)
        "step": step,
        "out0": out0,
        "out1": out0 + out,
        "sink": sink,
        "low": low,
        "rise": rise,
        "back0": back0,
        "back1": back0 + back,
        "down": down,
        "up": up,
        # kneel: deeper than the rear knee allows; the generator lifts the pelvis until that
        # knee rests on the floor (see synthetic._generate)
        "depth": rng.uniform(0.48, 0.53) if kneel else rng.uniform(0.12, 0.32),
        "shift": (rng.uniform(0.36, 0.42) if kneel else rng.uniform(0.4, 0.5) * step),
        "lean": rng.uniform(-0.05, 0.15) if kneel else rng.uniform(0.05, 0.3),
        "heel": rng.uniform(1.25, 1.45) if kneel else rng.uniform(0.5, 0.9),
        "kneel": kneel,
        "duration": lead + (back0 + back - out0) + tail,
    }


def disable_lunge(params: dict) -> dict:
    """The same timeline without the step (feet stay put), for when a foot is not planted."""
    p = dict(params)
    q = dict(p["lunge"])
    q.update(step=0.0, shift=0.0, depth=min(q["depth"], 0.25), heel=0.0, kneel=False)
    p["lunge"] = q
    return p


def _pick_arms(rng):
    return {0: (0,), 1: (1,), 2: (0, 1)}[int(rng.choice(3, p=[0.3, 0.3, 0.4]))]


def _jump_params(rng, t0):
    h = rng.uniform(0.08, 0.3)
    v0 = math.sqrt(2 * GRAVITY * h)
    d_prep, d_land = rng.uniform(0.12, 0.25), rng.uniform(0.08, 0.2)
    lead, prep = rng.uniform(0.25, 0.45), rng.uniform(0.35, 0.55)
    push = float(np.clip(2 * d_prep / v0, 0.12, 0.3))
    flight = 2 * v0 / GRAVITY
    absorb = float(np.clip(2 * d_land / v0, 0.1, 0.3))
    recover, tail = rng.uniform(0.4, 0.7), rng.uniform(0.25, 0.5)
    dist = rng.uniform(0.0, 0.5) if rng.uniform() < 0.5 else 0.0
    tk = t0 + lead + prep + push  # take-off time
    return {
        "height": h,
        "v0": v0,
        "d_prep": d_prep,
        "d_land": d_land,
        "t0": t0,
        "lead": lead,
        "prep": prep,
        "push": push,
        "flight": flight,
        "absorb": absorb,
        "recover": recover,
        "takeoff": tk,
        "land": tk + flight,
        "dist": dist,
        "tuck": rng.uniform(0.03, 0.12),
        "arm_up": rng.uniform(0.8, 1.8),
        "duration": lead + prep + push + flight + absorb + recover + tail,
    }


def disable_jump(params: dict) -> dict:
    """The same jump timeline without the flight (a crouch and rise), for infeasible take-offs."""
    p = dict(params)
    p.update(height=0.0, v0=0.0, dist=0.0, tuck=0.0)
    return p
