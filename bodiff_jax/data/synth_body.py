"""Footsteps and whole-body posing of the synthetic motion generator (private).

`footsteps` walks the gait phase frame by frame and plans where each foot lands: a stance
foot is pinned to the ground where it was put down (so it cannot slide), a swing foot flies
on a min-jerk arc to the spot the pelvis will be over at its next mid-stance. `pose_body` then
sets the pelvis height as high as the planted feet allow, and solves the legs and arms by
closed-form two-bone IK (knees and elbows are 1-DOF hinges, so they bend one way only), with
the spine, neck and head from the posture channels. World frame here: SMPL's, Y up.
"""

from __future__ import annotations

import math

import numpy as np

from bodiff_jax import geometry_np as gnp
from bodiff_jax.data import synth_plan as plan
from bodiff_jax.data import synth_rig as rig

LEFT, RIGHT = 0, 1
SIDES = (1.0, -1.0)  # +X is the body's left
MIN_STEP_SEP = 0.15  # metres between the balls of the feet, across the heading
_BALLS, _ANKLES, _KNEES, _HIPS = (10, 11), (7, 8), (4, 5), (1, 2)


def heading_axes(psi):
    """(N,) yaw -> forward (N, 3), left (N, 3) unit vectors in the Y-up world."""
    s, c = np.sin(psi), np.cos(psi)
    zero = np.zeros_like(psi)
    return np.stack([s, zero, c], -1), np.stack([c, zero, -s], -1)


def _minjerk(x: float) -> float:
    """Scalar `synth_plan.minjerk` (the frame loop is plain Python floats)."""
    x = min(max(x, 0.0), 1.0)
    return x * x * x * (10.0 + x * (-15.0 + 6.0 * x))


def _wrap(a):
    return (a + math.pi) % (2 * math.pi) - math.pi


class _Path:
    """Pelvis support path P (N, 3) and heading psi (N,), queried at any time (linear
    interpolation, linear extrapolation past the ends)."""

    def __init__(self, p, psi, dt):
        self.px, self.pz = p[:, 0].tolist(), p[:, 2].tolist()
        self.psi = psi.tolist()
        self.n, self.dt = p.shape[0], dt

    def at(self, time):
        x = time / self.dt
        n = self.n
        if n == 1:
            return self.px[0], self.pz[0], self.psi[0]
        if x <= 0.0:
            i, f = 0, x
        elif x >= n - 1:
            i, f = n - 2, x - (n - 2)
        else:
            i = int(x)
            f = x - i
        px, pz, ps = self.px, self.pz, self.psi
        return (
            px[i] + f * (px[i + 1] - px[i]),
            pz[i] + f * (pz[i + 1] - pz[i]),
            ps[i] + f * (ps[i + 1] - ps[i]),
        )


def footsteps(ch, path_p, psi, style, rest_balls, dt, rng):
    """Frame loop over the gait phase. Returns a dict of per-frame foot state, or None when a
    jump would take off with a foot in the air (the caller then drops that jump).

    ch needs m, f_stride, swing, g, heel_max, width, lead, no_step, flight_tau, flight_dist,
    tuck, rise. rest_balls: (2, 3) ball-of-foot rest positions relative to the pelvis.
    """
    n = path_p.shape[0]
    path = _Path(path_p, psi, dt)
    m, f, sw, g = (ch[k].tolist() for k in ("m", "f_stride", "swing", "g"))
    heel_max, width = ch["heel_max"].tolist(), ch["width"].tolist()
    no_step, flight_tau = ch["no_step"].tolist(), ch["flight_tau"].tolist()
    flight_dist, lift = ch["flight_dist"].tolist(), (ch["rise"] + 0.0).tolist()
    tuck = ch["tuck"].tolist()
    bx = [rest_balls[k, 0] for k in (0, 1)]
    bz = [rest_balls[k, 2] for k in (0, 1)]
    toe = [style.toe_out, -style.toe_out]
    lead_x, lead_z = ch["lead"][:, 0].tolist(), ch["lead"][:, 2].tolist()

    def nominal(time, foot, frame):
        x, z, ps = path.at(time)
        lat, fwd = bx[foot] * width[frame], bz[foot]
        s, c = math.sin(ps), math.cos(ps)
        return (
            x + lat * c + fwd * s + lead_x[frame],
            z - lat * s + fwd * c + lead_z[frame],
            ps + toe[foot],
        )

    out_pos = np.zeros((n, 2, 3))
    out_yaw, out_rho = np.zeros((n, 2)), np.zeros((n, 2))
    out_stance = np.zeros((n, 2), dtype=bool)
    out_swing_u = np.full((n, 2), np.nan)
    out_stance_p = np.full((n, 2), np.nan)
    phase_out = np.zeros(n)

    # initial phase: a quiet start stands on both feet
    s0 = sw[0]
    if m[0] < 0.5 and s0 < 0.5:
        phi = s0 + rng.uniform(0.0, 0.5 - s0) + (0.5 if rng.uniform() < 0.5 else 0.0)
    else:
        phi = rng.uniform()
    stance, plant, plant_yaw = [True, True], [None, None], [0.0, 0.0]
    lift_pos, lift_yaw, lift_rho, prev_u, rho_now = (
        [None, None],
        [0.0, 0.0],
        [0.0, 0.0],
        [0.0, 0.0],
        [0.0, 0.0],
    )
    rate0 = max(f[0], 1e-3)
    for foot in (0, 1):
        u_raw = (phi + 0.5 * foot) % 1.0
        prev_u[foot] = u_raw
        if u_raw < s0:  # mid-swing: it left the spot of its previous mid-stance
            stance[foot] = False
            t_lift = -u_raw / rate0
            x, z, yw = nominal((t_lift - (1 - s0) / (2 * rate0)) * m[0], foot, 0)
            lift_pos[foot], lift_yaw[foot] = (x, z), yw
            lift_rho[foot] = heel_max[0] * m[0]
        else:
            p = (u_raw - s0) / (1 - s0)
            x, z, yw = nominal((0.5 - p) * (1 - s0) / rate0 * m[0], foot, 0)
            plant[foot], plant_yaw[foot] = (x, z), yw

    cur = [plant[k] if stance[k] else lift_pos[k] for k in (0, 1)]  # last (x, z) of each foot
    in_flight, takeoff = False, [None, None]
    flight_dir = (0.0, 0.0)
    for t in range(n):
        now = t * dt
        ft = flight_tau[t]
        if not math.isnan(ft):  # a jump's flight phase
            if not in_flight:
                if not (stance[0] and stance[1]):
                    return None
                in_flight = True
                takeoff = [plant[0], plant[1]]
                ps = path.psi[t]
                flight_dir = (math.sin(ps), math.cos(ps))
            e = (_minjerk(ft)) * flight_dist[t]
            for foot in (0, 1):
                x0, z0 = takeoff[foot]
                out_pos[t, foot] = (
                    x0 + e * flight_dir[0],
                    lift[t] + tuck[t] * math.sin(math.pi * ft),
                    z0 + e * flight_dir[1],
                )
                out_yaw[t, foot] = plant_yaw[foot]
                out_rho[t, foot] = 0.35 * math.sin(math.pi * ft)
                rho_now[foot] = out_rho[t, foot]
            phase_out[t] = phi
            continue
        if in_flight:  # landed: the feet are down where the flight took them
            in_flight = False
            d = flight_dist[t - 1]
            for foot in (0, 1):
                x0, z0 = takeoff[foot]
                plant[foot] = (x0 + d * flight_dir[0], z0 + d * flight_dir[1])
        s = sw[t]
        rate = max(f[t], 1e-3)
        for foot in (0, 1):
            u_raw = (phi + 0.5 * foot) % 1.0
            if stance[foot] and u_raw < prev_u[foot] - 0.5:  # phase wrapped: lift off
                stance[foot] = False
                lift_pos[foot], lift_yaw[foot], lift_rho[foot] = (
                    plant[foot],
                    plant_yaw[foot],
                    rho_now[foot],
                )
            prev_u[foot] = u_raw
            if not stance[foot]:
                u = min(u_raw / s, 1.0)
                t_mid = now + (1.0 - u) * s / rate + m[t] * (1.0 - s) / (2.0 * rate)
                tx, tz, tyaw = nominal(t_mid, foot, t)
                # never land on (or across) the other foot: keep 15 cm to its side
                other = 1 - foot
                ox, oz = plant[other] if stance[other] else cur[other]
                ps = path.at(t_mid)[2]
                lx_, lz_ = math.cos(ps), -math.sin(ps)  # the body's left
                sep = ((tx - ox) * lx_ + (tz - oz) * lz_) * SIDES[foot]
                if sep < MIN_STEP_SEP:
                    tx += (MIN_STEP_SEP - sep) * SIDES[foot] * lx_
                    tz += (MIN_STEP_SEP - sep) * SIDES[foot] * lz_
                if u_raw >= s:  # touch down on the current target
                    stance[foot] = True
                    plant[foot], plant_yaw[foot] = (tx, tz), tyaw
                else:
                    lx, lz = lift_pos[foot]
                    e = _minjerk(u)
                    step = math.hypot(tx - lx, tz - lz)
                    clear = style.clearance + g[t] * style.kick
                    h = clear * min(max(step / 0.3, 0.3), 1.0)
                    bump = math.sin(math.pi * u) ** 2
                    # running: the heel kicks up early in the swing
                    lift_u = u ** (1.0 - 0.3 * g[t])
                    hbump = math.sin(math.pi * lift_u) ** 2
                    dyaw = _wrap(tyaw - lift_yaw[foot])
                    sx, sz = lx + e * (tx - lx), lz + e * (tz - lz)
                    # swing around (not through) the planted foot: push out sideways near it
                    ps = path.psi[t]
                    lx_, lz_ = math.cos(ps), -math.sin(ps)
                    dx, dz = sx - ox, sz - oz
                    sep = (dx * lx_ + dz * lz_) * SIDES[foot]
                    along = abs(dx * math.sin(ps) + dz * math.cos(ps))  # distance fore/aft
                    near = 1.0 - _minjerk((along - 0.12) / 0.2)
                    if sep < MIN_STEP_SEP and near > 0.0:
                        push = (MIN_STEP_SEP - sep) * near * bump
                        sx, sz = sx + push * SIDES[foot] * lx_, sz + push * SIDES[foot] * lz_
                    cur[foot] = (sx, sz)
                    out_pos[t, foot] = (sx, h * hbump, sz)
                    out_yaw[t, foot] = lift_yaw[foot] + e * dyaw
                    rho = lift_rho[foot] * (1.0 - (_minjerk(u / 0.45))) - 0.12 * m[t] * bump
                    out_rho[t, foot] = rho
                    rho_now[foot] = rho
                    out_swing_u[t, foot] = u
                    continue
            # stance: pinned
            p = min(max((u_raw - s) / (1.0 - s), 0.0), 1.0)
            p0 = 0.55 - 0.25 * g[t]
            rho = heel_max[t] * m[t] * (_minjerk((p - p0) / (1.0 - p0)))
            x, z = plant[foot]
            out_pos[t, foot] = (x, 0.0, z)
            cur[foot] = (x, z)
            out_yaw[t, foot] = plant_yaw[foot]
            out_rho[t, foot] = rho
            rho_now[foot] = rho
            out_stance[t, foot] = True
            out_stance_p[t, foot] = p
        phase_out[t] = phi
        need = not (stance[0] and stance[1])
        if not need and not no_step[t]:
            for foot in (0, 1):
                x, z, yw = nominal(now, foot, t)
                px, pz = plant[foot]
                if (
                    math.hypot(px - x, pz - z) > style.step_thr
                    or abs(_wrap(plant_yaw[foot] - yw)) > 0.3
                ):
                    need = True
        phi += dt * f[t] * (1.0 if need else m[t])
    return {
        "ball": out_pos,
        "yaw": out_yaw,
        "rho": out_rho,
        "stance": out_stance,
        "swing_u": out_swing_u,
        "stance_p": out_stance_p,
        "phase": phase_out,
    }


def apply_foot_events(feet, events, psi, dt):
    """Lunge / kneel steps on top of the planned footsteps (in place) -> False when a foot
    that should step is not planted on both feet for the whole event (the caller then drops
    the step). Each event: one foot swings `step` metres forward along the heading it had at
    lift-off, stays planted there, then swings back onto the spot it left; the other foot
    stays planted and rolls onto its ball (heel up by `heel` rad times the sink profile)."""
    n = feet["ball"].shape[0]
    t = np.arange(n) * dt
    for ev in events:
        k = ev["foot"]
        span = (t >= ev["out0"] - 0.05) & (t <= ev["back1"] + 0.05)
        if not span.any() or not feet["stance"][span].all():
            return False
        i0 = int(np.flatnonzero(span)[0])
        start = feet["ball"][i0, k].copy()  # (3,) on the floor
        fwd = np.array([math.sin(psi[i0]), 0.0, math.cos(psi[i0])])
        goal = start + ev["step"] * fwd
        u_out = (t - ev["out0"]) / (ev["out1"] - ev["out0"])
        u_back = (t - ev["back0"]) / (ev["back1"] - ev["back0"])
        for u, a, b in ((u_out, start, goal), (u_back, goal, start)):
            swing = (u >= 0.0) & (u < 1.0)
            uu = u[swing]
            e = plan.minjerk(uu)[:, None]
            pos = a + e * (b - a)
            pos[:, 1] = 0.07 * np.sin(np.pi * uu) ** 2  # toe clearance
            feet["ball"][swing, k] = pos
            feet["stance"][swing, k] = False
            feet["swing_u"][swing, k] = uu
            feet["stance_p"][swing, k] = np.nan
        there = (u_out >= 1.0) & (u_back < 0.0)
        feet["ball"][there, k] = goal
        feet["stance_p"][there, k] = np.nan
        rear = 1 - k
        feet["rho"][:, rear] = np.maximum(feet["rho"][:, rear], ev["heel"] * ev["frac"])
    return True


def _min_filter(x, radius):
    """(N,) running minimum over [i - radius, i + radius], edges padded with the end values."""
    pad = np.pad(x, radius, mode="edge")
    return np.lib.stride_tricks.sliding_window_view(pad, 2 * radius + 1).min(-1)


def _max_filter(x, radius):
    """(N,) running maximum over [i - radius, i + radius], edges padded with the end values."""
    pad = np.pad(x, radius, mode="edge")
    return np.lib.stride_tricks.sliding_window_view(pad, 2 * radius + 1).max(-1)


def upper_envelope(x, radius):
    """(N,) -> a smooth curve that is never below x (dilation, then two box blurs)."""
    if radius < 2 or x.shape[0] < 2:
        return x.copy()
    y = _max_filter(x, radius)
    return _box_filter(_box_filter(y, radius // 2), radius // 2)


def _box_filter(x, radius):
    """(N,) running mean over [i - radius, i + radius], edges padded with the end values."""
    c = np.concatenate([[0.0], np.cumsum(np.pad(x, radius, mode="edge"))])
    return (c[2 * radius + 1 :] - c[: -2 * radius - 1]) / (2 * radius + 1)


def lower_envelope(x, radius):
    """(N,) -> a smooth curve that never exceeds x: erosion over +-radius frames, then two
    box blurs of radius radius // 2 (a blurred value averages eroded values within +-radius,
    each of which is <= x at the centre)."""
    if radius < 2 or x.shape[0] < 2:
        return x.copy()
    y = _min_filter(x, radius)
    return _box_filter(_box_filter(y, radius // 2), radius // 2)


def _bump(u):
    return np.where(np.isnan(u), 0.0, np.sin(np.pi * np.nan_to_num(u)) ** 2)


class Rig:
    """Skeleton constants: offsets (22, 3), rest joints, hinge solvers for legs and arms."""

    def __init__(self, offsets, parents):
        from bodiff_jax.skeleton import rest_joints_from_offsets

        self.offsets = np.asarray(offsets, np.float64)
        self.parents = tuple(parents)
        self.rest = rest_joints_from_offsets(self.offsets, self.parents)
        self.rest_balls = self.rest[list(_BALLS)]  # (2, 3) relative to the pelvis
        self.h_nom = float(-self.rest_balls[:, 1].mean())  # pelvis height, feet flat at rest
        o = self.offsets
        self.legs = [
            rig.Hinge(o[k], o[a], (1, 0, 0), (0, 0, 1), 0.02, 2.6) for k, a in zip(_KNEES, _ANKLES)
        ]
        self.arms = [
            rig.Hinge(o[18], o[20], (0, -1, 0), (0, 0, -1), 0.05, 2.5),
            rig.Hinge(o[19], o[21], (0, 1, 0), (0, 0, -1), 0.05, 2.5),
        ]
        self.upper_arm = (float(np.linalg.norm(o[18])), float(np.linalg.norm(o[19])))
        self.fore_arm = (float(np.linalg.norm(o[20])), float(np.linalg.norm(o[21])))


def pose_body(ch, feet, path_p, psi, style, rig_: Rig, dt, rng):
    """Local rotations (N, 22, 3, 3) and pelvis positions (N, 3), Y-up world."""
    n = path_p.shape[0]
    t = np.arange(n) * dt
    off = rig_.offsets
    m, g, speed = ch["m"], ch["g"], ch["speed"]
    fwd, left = heading_axes(psi)
    up = np.array([0.0, 1.0, 0.0])
    bump_sw = _bump(feet["swing_u"])  # (N, 2)
    bump_st = _bump(feet["stance_p"])
    walk = m * (1.0 - g)
    phase = feet["phase"]

    # --- pelvis: horizontal offsets, orientation, target height
    sway_x = plan.smooth_noise(rng, t, style.idle_sway, 0.1, 0.4)
    sway_z = plan.smooth_noise(rng, t, 0.6 * style.idle_sway, 0.1, 0.4)
    side_bias = bump_sw[:, RIGHT] - bump_sw[:, LEFT]  # + while the right foot swings
    x_off = ch["shift_x"] + (1 - m) * sway_x + style.lat_sway * (1 - 0.6 * g) * m * side_bias
    z_off = -ch["back"] + (1 - m) * sway_z
    pel_xz = path_p + x_off[:, None] * left + z_off[:, None] * fwd
    lean = (
        style.lean
        + ch["lean_seg"]
        + ch["lean_ev"]
        + ch["lean_reach"]
        + 0.04 * np.minimum(speed, 1.5) * (1 - g)
        + plan.smooth_noise(rng, t, 0.015, 0.1, 0.5)
    )
    gait_c = np.cos(2 * np.pi * (phase - 0.4))
    pel_yaw = -style.pelvis_yaw * m * gait_c
    pel_roll = style.pelvis_roll * walk * side_bias + 1.5 * ch["shift_x"]
    r_pelvis = gnp.rot_y(psi + pel_yaw) @ gnp.rot_x(0.4 * lean) @ gnp.rot_z(pel_roll)
    head_yaw = (
        ch["head_yaw"]
        + 0.3 * np.interp(t + 0.3, t, ch["yaw_rate"])
        + plan.smooth_noise(rng, t, 0.08, 0.1, 0.5)
    )
    twist = (
        (style.pelvis_yaw + style.thorax_yaw) * m * gait_c
        + ch["twist_reach"]
        + 0.3 * ch["head_yaw"]
        + plan.smooth_noise(rng, t, 0.03, 0.1, 0.5)
    )
    bend = -0.8 * pel_roll + ch["bend_reach"] + plan.smooth_noise(rng, t, 0.02, 0.1, 0.5)
    h_des = (
        rig_.h_nom
        - style.knee_drop
        - ch["drop"]
        - 0.015 * walk
        - 0.05 * g * m
        + style.bob * walk * (bump_sw.sum(1))
        - style.run_bob * g * bump_st.sum(1)
        + ch["rise"]
    )
    h_lift = ch.get("h_lift")  # extra pelvis height that keeps the knees off the floor

    # --- feet: orientation, ankle targets, the pelvis height they allow
    ball, yaw = feet["ball"].copy(), feet["yaw"]
    rho = feet["rho"].copy()
    stance = feet["stance"]
    hip_off = np.stack([r_pelvis @ off[h] for h in _HIPS], 1)  # (N, 2, 3)

    def ankle_targets(rho_):
        r_foot = gnp.rot_y(yaw) @ gnp.rot_x(rho_)  # (N, 2, 3, 3)
        ball_off = np.stack([off[b] for b in _BALLS])  # (2, 3)
        return r_foot, ball - (r_foot @ ball_off[None, :, :, None])[..., 0]

    r_foot, ankle = ankle_targets(rho)
    reach = np.array([0.995 * leg.max_reach for leg in rig_.legs])
    horiz = np.hypot(
        pel_xz[:, None, 0] + hip_off[..., 0] - ankle[..., 0],
        pel_xz[:, None, 2] + hip_off[..., 2] - ankle[..., 2],
    )
    h_max = ankle[..., 1] - hip_off[..., 1] + np.sqrt(np.maximum(reach**2 - horiz**2, 0.0))
    # only planted feet hold the pelvis down; a swing foot out of reach just hangs short
    h_max = np.where(stance, h_max, np.inf).min(1)
    h = lower_envelope(np.minimum(h_des, h_max), max(2, round(0.1 / dt)))  # +-0.1 s
    if h_lift is not None:
        h = h + h_lift
    pelvis = pel_xz + h[:, None] * up  # (N, 3); path_p has y = 0

    # --- spine, neck, head
    loc = np.broadcast_to(np.eye(3), (n, 22, 3, 3)).copy()
    loc[:, 0] = r_pelvis
    spine = gnp.rot_y(twist / 3) @ gnp.rot_x(0.2 * lean) @ gnp.rot_z(bend / 3)
    for j in (3, 6, 9):
        loc[:, j] = spine
    glob, _ = gnp.forward_kinematics(loc[:, :10], off[:10], pelvis, rig_.parents[:10])
    r_s3 = glob[:, 9]
    pitch = (
        style.head_pitch
        + ch["head_pitch"]
        + plan.smooth_noise(rng, t, 0.05, 0.1, 0.6)
        + 0.08 * ch["drop"]
    )
    roll = plan.smooth_noise(rng, t, 0.03, 0.1, 0.5)
    r_head = gnp.rot_y(psi + head_yaw) @ gnp.rot_x(pitch) @ gnp.rot_z(roll)
    aa = gnp.matrix_to_axis_angle(np.swapaxes(r_s3, -1, -2) @ r_head)
    ang = np.linalg.norm(aa, axis=-1, keepdims=True)
    aa = aa * np.minimum(1.0, 1.4 / np.maximum(ang, 1e-9))
    loc[:, 12] = gnp.axis_angle_to_matrix(0.4 * aa)
    loc[:, 15] = gnp.axis_angle_to_matrix(0.6 * aa)

    # --- arms: hand targets (swing / events), collars, two-bone IK, wrists
    for a, side in enumerate(SIDES):
        loc[:, 13 + a] = gnp.rot_z(side * style.droop)
    glob, pos = gnp.forward_kinematics(loc, off, pelvis, rig_.parents)
    swing_amp = style.arm_amp * ch["arm_gain"] * np.clip(speed / 1.3, 0.0, 1.2) * (1 + 0.2 * g)
    arm_c = np.cos(2 * np.pi * (phase - 0.4 - style.arm_phase))
    heading = np.stack([left, np.broadcast_to(up, left.shape), fwd], -1)  # columns x, y, z
    targets = np.zeros((n, 2, 3))
    for a, side in enumerate(SIDES):
        asym = style.arm_asym if a == LEFT else 1.0 / style.arm_asym
        alpha = (
            -side * asym * swing_amp * arm_c
            + 0.05
            + ch["arms_fwd"]
            + ch["jump_arm"]
            + plan.smooth_noise(rng, t, 0.04, 0.1, 0.6)
        )
        beta = (
            style.elbow
            + (style.run_elbow - style.elbow) * g * m
            + 0.3 * np.maximum(alpha, 0.0)
            + plan.smooth_noise(rng, t, 0.05, 0.1, 0.6)
        )
        gamma = style.abduct + plan.smooth_noise(rng, t, 0.03, 0.1, 0.6)
        u_dir = np.stack(
            [side * np.sin(gamma), -np.cos(gamma) * np.cos(alpha), np.cos(gamma) * np.sin(alpha)],
            -1,
        )
        f_dir = rig.normalize(
            np.stack([side * 0.6 * np.sin(gamma), -np.cos(alpha + beta), np.sin(alpha + beta)], -1)
        )
        rel = rig_.upper_arm[a] * u_dir + rig_.fore_arm[a] * f_dir
        shoulder = pos[:, 16 + a]
        swing_tgt = shoulder + (r_s3 @ rel[..., None])[..., 0]
        e_w, e_t = ch["e_world"][:, a], ch["e_thorax"][:, a]
        world_tgt = e_w[:, None] * path_p + (heading @ ch["tgt_world"][:, a, :, None])[..., 0]
        thor_tgt = e_t[:, None] * shoulder + (r_s3 @ ch["tgt_thorax"][:, a, :, None])[..., 0]
        # blend swing and action targets around the shoulder (direction and distance apart,
        # bulging forward-out), so a hand going from hanging to overhead never passes
        # through the shoulder
        e = np.clip(e_w + e_t, 0.0, 1.0)
        action = (world_tgt + thor_tgt) / np.maximum(e_w + e_t, 1e-9)[:, None]
        rel_s, rel_a = swing_tgt - shoulder, action - shoulder
        dist_s, dist_a = np.linalg.norm(rel_s, axis=-1), np.linalg.norm(rel_a, axis=-1)
        bulge = r_s3 @ rig.normalize(np.array([side * 0.5, 0.0, 1.0]))  # (N, 3)
        direction = rig.normalize(
            (1 - e)[:, None] * rel_s / np.maximum(dist_s, 1e-9)[:, None]
            + e[:, None] * rel_a / np.maximum(dist_a, 1e-9)[:, None]
            + (2.4 * e * (1 - e))[:, None] * bulge
        )
        jitter = np.stack([plan.smooth_noise(rng, t, 0.008, 0.2, 1.0) for _ in range(3)], -1)
        targets[:, a] = shoulder + ((1 - e) * dist_s + e * dist_a)[:, None] * direction + jitter
        # collar: shrug as the arm rises, protract as it reaches forward
        d = rig.normalize(
            (np.swapaxes(r_s3, -1, -2) @ (targets[:, a] - shoulder)[..., None])[..., 0]
        )
        elev = np.clip(d[:, 1] + 0.2, 0.0, 1.2)
        loc[:, 13 + a] = gnp.rot_y(-side * 0.2 * np.clip(d[:, 2], 0.0, 1.0)) @ gnp.rot_z(
            side * (style.droop + 0.3 * elev)
        )
    glob, pos = gnp.forward_kinematics(loc, off, pelvis, rig_.parents)
    wrist_noise = np.stack([plan.smooth_noise(rng, t, 0.1, 0.1, 0.7) for _ in range(6)], -1)
    for a, side in enumerate(SIDES):
        # the elbow points out and back (away from where forearms bend to), a direction no
        # hand target or swing comes near, so the swivel never flips
        pole_local = np.array([side * style.pole, -0.3, -0.7])
        pole = (glob[:, 13 + a] @ pole_local[:, None])[..., 0]
        sh_loc, el_loc, _, _ = rig_.arms[a].solve(
            pos[:, 16 + a], targets[:, a], glob[:, 13 + a], pole, soft_weight=1.0
        )
        loc[:, 16 + a], loc[:, 18 + a] = sh_loc, el_loc
        w = (
            np.asarray(style.wrist) * np.array([1.0, side, side])
            + ch["wrist"][:, a]
            + wrist_noise[:, 3 * a : 3 * a + 3]
        )
        loc[:, 20 + a] = gnp.axis_angle_to_matrix(w)

    # --- legs: two-bone IK to the ankle targets; lift heels where the ankle would over-bend
    hips = pelvis[:, None] + hip_off
    # a swing foot left behind (or thrown ahead) rises until the leg can reach it with the
    # knee bent: the heel kick of running, the toe clearance of walking. The usable reach
    # eases from 99.5% of the leg at lift-off to 93% mid-swing and back at touch-down.
    u = np.nan_to_num(feet["swing_u"])
    swinging = ~np.isnan(feet["swing_u"])
    frac = 0.995 - 0.065 * np.where(
        swinging, plan.minjerk(u / 0.4) * plan.minjerk((1 - u) / 0.3), 0.0
    )
    for k in (0, 1):
        reach_k = frac[:, k] * rig_.legs[k].max_reach
        horiz = np.hypot(hips[:, k, 0] - ankle[:, k, 0], hips[:, k, 2] - ankle[:, k, 2])
        allowed = np.sqrt(np.maximum(reach_k**2 - horiz**2, 0.0))
        raise_by = np.maximum(hips[:, k, 1] - allowed - ankle[:, k, 1], 0.0)
        ball[:, k, 1] += np.where(swinging[:, k], raise_by, 0.0)
    r_foot, ankle = ankle_targets(rho)
    knee_out = 0.5 * style.toe_out + 0.05 + 0.3 * ch["drop"]
    # a swinging leg reaching past 97% of its length is held a little short (soft limit), so
    # the knee never snaps straight; full weight mid-swing, none at lift-off and touch-down
    u = feet["swing_u"]
    w_soft = np.where(
        np.isnan(u),
        0.0,
        plan.minjerk(np.nan_to_num(u) / 0.1) * plan.minjerk((1.0 - np.nan_to_num(u)) / 0.2),
    )
    for it in range(3):
        for k, side in enumerate(SIDES):
            pole = np.stack(
                [
                    np.sin(yaw[:, k] + side * knee_out),
                    np.zeros(n),
                    np.cos(yaw[:, k] + side * knee_out),
                ],
                -1,
            )
            hip_loc, knee_loc, hip_glob, _ = rig_.legs[k].solve(
                hips[:, k], ankle[:, k], r_pelvis, pole, soft_weight=w_soft[:, k]
            )
            loc[:, _HIPS[k]], loc[:, _KNEES[k]] = hip_loc, knee_loc
            ankle_loc = np.swapaxes(hip_glob @ knee_loc, -1, -2) @ r_foot[:, k]
            loc[:, _ANKLES[k]] = ankle_loc
            if it < 2:
                dorsi = -gnp.matrix_to_axis_angle(ankle_loc)[:, 0]
                rho[:, k] += np.maximum(dorsi - 0.5, 0.0)  # (a planted foot rolls onto its ball)
        r_foot, ankle = ankle_targets(rho)
    for k in (0, 1):
        # a swinging foot points along the shin rather than staying level: ease the ankle
        # back toward 20 deg of dorsiflexion at most (weighted by the swing bump, so the
        # pose is unchanged at lift-off and touch-down)
        aa = gnp.matrix_to_axis_angle(loc[:, _ANKLES[k]])
        toes_down = bump_sw[:, k] * (np.maximum(aa[:, 0], -0.35) - aa[:, 0])
        # the toes drop by at most |ankle->ball| per radian: keep the ball above the ground
        reach_down = np.linalg.norm(off[_BALLS[k]])
        aa[:, 0] += np.minimum(toes_down, np.maximum(ball[:, k, 1], 0.0) / reach_down)
        loc[:, _ANKLES[k]] = gnp.axis_angle_to_matrix(aa)
        # toes stay flat on the floor while the heel is up; they relax mid-swing
        loc[:, _BALLS[k]] = gnp.rot_x(-np.clip(rho[:, k], 0.0, 0.8) * (1.0 - bump_sw[:, k]))
    return loc, pelvis
