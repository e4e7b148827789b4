"""Control channels of the synthetic motion generator (private): a plan of activity segments
(`plan`) -> per-frame channels. Locomotion velocity and yaw rate are blended by a smooth
partition of unity over the segments; event profiles (crouch depth, sitting, lunges, jumps,
torso lean, gaze, hand targets) are zero at their segment's edges and simply add up.
"""

from __future__ import annotations

import numpy as np

from bodiff_jax.data.synthetic.plan import (
    ACT,
    GRAVITY,
    envelope,
    hermite,
    keyframes,
    minjerk,
    minjerk_rate,
    smoothstep,
)


def _partition(segs, t, rng, config):
    """(K, N) smooth partition of unity over segments (blends centred on the boundaries)."""
    k = len(segs)
    edges = [np.ones_like(t)]
    for i in range(1, k):
        a, b = segs[i - 1], segs[i]
        half = 0.5 * rng.uniform(*config.transition_seconds)
        dv = abs(b.params.get("v_fwd", 0.0) - a.params.get("v_fwd", 0.0))
        half = max(half, 0.45 * dv)  # speed changes take ~0.9 s per m/s
        half = min(half, 0.4 * (a.t1 - a.t0), 0.4 * (b.t1 - b.t0))
        edges.append(smoothstep((t - (b.t0 - half)) / (2 * half)))
    edges.append(np.zeros_like(t))
    return np.stack([edges[i] - edges[i + 1] for i in range(k)])


def _yaw_rate(path, t):
    if path["kind"] == "curve":
        return np.full_like(t, path["rate"])
    if path["kind"] == "slalom":
        return path["amp"] * np.sin(2 * np.pi * path["freq"] * t + path["phase"])
    return path["angle"] / path["dur"] * minjerk_rate((t - path["start"]) / path["dur"])


def build_channels(rng, segs, t, style, config) -> dict:
    """Per-frame control channels (see the module docstring). t: (N,) seconds."""
    n = t.shape[0]
    w = _partition(segs, t, rng, config)
    z = np.zeros(n)
    ch = {
        k: z.copy()
        for k in (
            "v_fwd",
            "v_side",
            "yaw_rate",
            "arm_gain",
            "lean_seg",
            "drop",
            "back",
            "lean_ev",
            "arms_fwd",
            "head_yaw",
            "head_pitch",
            "shift_x",
            "rise",
            "jump_disp",
            "jump_arm",
            "tuck",
            "lean_reach",
            "bend_reach",
            "twist_reach",
        )
    }
    ch["flight_tau"] = np.full(n, np.nan)
    ch["flight_dist"] = z.copy()
    ch["no_step"] = np.zeros(n, dtype=bool)
    ch["foot_events"] = []
    ch["e_world"], ch["e_thorax"] = np.zeros((n, 2)), np.zeros((n, 2))
    ch["tgt_world"], ch["tgt_thorax"] = np.zeros((n, 2, 3)), np.zeros((n, 2, 3))
    ch["wrist"] = np.zeros((n, 2, 3))
    label = np.zeros(n, dtype=np.int8)
    for k, seg in enumerate(segs):
        p = seg.params
        label[(t >= seg.t0) & (t < seg.t1)] = seg.act
        wk = w[k]
        if seg.act == ACT["jump"]:
            _add_jump(ch, p, t)
            continue
        var = 1.0 + p["speed_var"] * np.sin(2 * np.pi * p["speed_freq"] * t + p["speed_phase"])
        ch["v_fwd"] += wk * p["v_fwd"] * var
        ch["v_side"] += wk * p["v_side"] * var
        ch["yaw_rate"] += wk * _yaw_rate(p["path"], t)
        ch["arm_gain"] += wk * p["arm_gain"]
        ch["lean_seg"] += wk * p["lean"]
        if "crouch" in p:
            _add_crouch(ch, p, t)
        if "sit" in p:
            _add_sit(ch, p["sit"], t)
        if "lunge" in p:
            _add_lunge(ch, p["lunge"], t)
        if "shift" in p:
            s = p["shift"]
            ch["shift_x"] += s["amp"] * envelope(t, s["start"], seg.t1, s["rise"], s["rise"])
        for ov in p["overlays"]:
            _add_overlay(ch, ov, seg, t)
    ch["label"] = label
    return ch


def _add_crouch(ch, p, t):
    c = p["crouch"]
    env = envelope(t, c["start"], c["end"], c["down"], c["up"])
    drop = c["depth"] * env
    stoop = 1.0 - c["squat"]
    ch["drop"] += drop
    ch["back"] += drop * (0.3 + 0.5 * stoop)
    ch["lean_ev"] += env * c["lean"] + drop * (0.3 + 0.6 * stoop)
    ch["arms_fwd"] += env * c["arms_fwd"] * 1.3 * c["depth"] / 0.45
    if "look_down" in p:
        ch["head_pitch"] += env * p["look_down"]


def _add_sit(ch, s, t):
    t0, t1, t2, t3 = s["start"], s["seated"], s["stand"], s["stand"] + s["up"]
    frac = keyframes(t, [t0, t1, t2, t3], [0.0, 1.0, 1.0, 0.0])
    # rising: the pelvis leaves the seat only after the trunk has leant forward
    rise = keyframes(t, [t2, t2 + 0.35 * s["up"], t3], [1.0, 0.97, 0.0])
    frac = np.where(t >= t2, rise, frac)
    ch["drop"] += s["depth"] * frac
    ch["back"] += s["back"] * frac
    lean = keyframes(
        t,
        [t0, t0 + 0.55 * s["down"], t1, t2, t2 + 0.4 * s["up"], t3],
        [0.0, s["lean_move"], s["lean_seated"], s["lean_seated"], s["lean_move"], 0.0],
    )
    ch["lean_ev"] += lean
    ch["arms_fwd"] += s["arms_fwd"] * frac
    ch["no_step"] |= (t >= t0 - 0.2) & (t < t3 + 0.2)


def _add_lunge(ch, q, t):
    frac = keyframes(t, [q["sink"], q["low"], q["rise"], q["rise"] + q["up"]], [0, 1, 1, 0])
    ch["drop"] += q["depth"] * frac
    # the pelvis moves forward with the stepping foot (about midway between the feet when it
    # lands and when it lifts again, so both legs reach the floor), over the front foot while
    # low, and back over the rear foot as the front one returns
    mid = 0.4 * q["step"]
    shift = keyframes(
        t, [q["out0"], q["out1"], q["low"], q["rise"], q["back0"], q["back1"]],
        [0.0, mid, q["shift"], q["shift"], mid, 0.0],
    )  # fmt: skip
    ch["back"] -= shift
    ch["lean_ev"] += q["lean"] * frac
    ch["arms_fwd"] += 0.2 * frac
    ch["no_step"] |= (t >= q["out0"] - 0.6) & (t < q["back1"] + 0.2)
    if q["step"] > 0:
        ch["foot_events"].append(dict(q, frac=frac))


def _add_jump(ch, p, t):
    tau = t - p["t0"]
    tp = p["lead"] + p["prep"]  # push starts
    tk, tl = tp + p["push"], tp + p["push"] + p["flight"]
    ta = tl + p["absorb"]
    drop = np.select(
        [tau < tp, tau < tk, tau < tl, tau < ta],
        [
            p["d_prep"] * minjerk((tau - p["lead"]) / p["prep"]),
            hermite((tau - tp) / p["push"], p["d_prep"], 0.0, 0.0, -p["v0"], p["push"]),
            0.0 * tau,
            hermite((tau - tl) / p["absorb"], 0.0, p["v0"], p["d_land"], 0.0, p["absorb"]),
        ],
        p["d_land"] * (1.0 - minjerk((tau - ta) / p["recover"])),
    )
    ch["drop"] += drop
    ch["back"] += 0.3 * drop
    in_flight = (tau >= tk) & (tau < tl) & (p["height"] > 0)
    s = tau - tk
    ch["rise"] += np.where(in_flight, p["v0"] * s - 0.5 * GRAVITY * s * s, 0.0)
    ch["flight_tau"] = np.where(in_flight, s / max(p["flight"], 1e-6), ch["flight_tau"])
    ch["flight_dist"] = np.where(in_flight, p["dist"], ch["flight_dist"])
    ch["tuck"] += np.where(in_flight, p["tuck"], 0.0)
    ch["jump_disp"] += p["dist"] * smoothstep((tau - tp) / (ta - tp))
    keys = [p["lead"], tp, tk + 0.3 * p["flight"], ta, ta + p["recover"]]
    ch["jump_arm"] += keyframes(tau, keys, [0.0, -0.7, p["arm_up"], 0.3, 0.0])
    ch["lean_ev"] += keyframes(tau, keys, [0.0, 0.35, 0.05, 0.25, 0.0])
    ch["no_step"] |= (tau >= 0.5 * p["lead"]) & (tau < ta + p["recover"])


def _add_overlay(ch, ov, seg, t):
    kind = ov["kind"]
    if kind == "look":
        times, yaw, pitch, move = ov["times"], ov["yaw"], ov["pitch"], ov["move"]
        kt, ky, kp = [seg.t0], [0.0], [0.0]
        for ti, yi, pi in zip(times, yaw, pitch):
            ti = max(ti, kt[-1] + 0.05)
            kt += [ti, ti + move]
            ky += [ky[-1], yi]
            kp += [kp[-1], pi]
        end = max(seg.t1 - 0.05, kt[-1] + 0.3)
        kt += [end - 0.35 if end - 0.35 > kt[-1] else kt[-1] + 0.01, end]
        ky += [ky[-1], 0.0]
        kp += [kp[-1], 0.0]
        ch["head_yaw"] += keyframes(t, kt, ky)
        ch["head_pitch"] += keyframes(t, kt, kp)
        return
    env = envelope(t, ov["start"], ov["end"], ov["rise"], ov["rise"])
    for a in ov["arms"]:
        side = 1.0 if a == 0 else -1.0
        if kind == "wave":
            osc = np.sin(2 * np.pi * ov["freq"] * t + ov["phase"])
            vec = np.stack(
                [
                    side * (0.18 + ov["amp"] * osc),
                    np.full_like(t, ov["height"]),
                    np.full_like(t, ov["fwd"]),
                ],
                -1,
            )
            ch["e_thorax"][:, a] += env
            ch["tgt_thorax"][:, a] += env[:, None] * vec
            ch["wrist"][:, a, 2] += env * 0.25 * osc * side
        elif kind == "hold":
            o = ov["offset"]
            vec = np.array([-side * o[0], o[1], o[2]])
            ch["e_thorax"][:, a] += env
            ch["tgt_thorax"][:, a] += env[:, None] * vec
            ch["wrist"][:, a, 0] += env * 0.3
        else:  # reach / pick: targets in the heading frame, held in turn
            span = ov["end"] - ov["start"] - 2 * ov["rise"]
            # seconds from one target to the next; each is held >= 0.2 s (gestures 0.1 s)
            move = ov.get("move", 0.6)
            dwell = 0.1 if kind == "gesture" else 0.2
            n = min(len(ov["targets"][a]), max(1, int((span + move) // (move + dwell))))
            tg = np.asarray(ov["targets"][a][:n])
            hold = (span - move * (n - 1)) / n
            keys, vals = [], []
            for i in range(n):
                t_in = ov["start"] + ov["rise"] + i * (hold + move)
                if i:
                    keys.append(t_in - move)
                    vals.append(tg[i - 1])
                keys.append(t_in)
                vals.append(tg[i])
            local = keyframes(t, keys, vals) if n > 1 else np.broadcast_to(tg[0], (t.shape[0], 3))
            ch["e_world"][:, a] += env
            ch["tgt_world"][:, a] += env[:, None] * local
            ch["wrist"][:, a, 0] += env * {"pick": 0.4, "gesture": 0.1}.get(kind, -0.2)
            if kind == "reach":
                horiz = np.hypot(local[:, 0], local[:, 2])
                far = np.clip(1.1 * (horiz - 0.4), 0.0, 0.4) + np.clip(0.8 - local[:, 1], 0.0, 0.4)
                ch["lean_reach"] += 0.5 * env * far * local[:, 2] / np.maximum(horiz, 1e-3)
                ch["bend_reach"] -= 0.5 * env * far * local[:, 0] / np.maximum(horiz, 1e-3)
                ch["twist_reach"] += 0.5 * env * 0.35 * np.arctan2(local[:, 0], local[:, 2])
