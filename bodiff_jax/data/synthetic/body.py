"""Footsteps of the synthetic motion generator (private).

`footsteps` walks the gait phase frame by frame and plans where each foot lands: a stance
foot is pinned to the ground where it was put down (so it cannot slide), a swing foot flies
on a min-jerk arc to the spot the pelvis will be over at its next mid-stance; the envelope
filters here shape the pelvis height that `pose.pose_body` then sets. World frame here:
SMPL's, Y up.
"""

from __future__ import annotations

import math

import numpy as np

from bodiff_jax.data.synthetic import plan

SIDES = (1.0, -1.0)  # +X is the body's left
MIN_STEP_SEP = 0.15  # metres between the balls of the feet, across the heading


def heading_axes(psi):
    """(N,) yaw -> forward (N, 3), left (N, 3) unit vectors in the Y-up world."""
    s, c = np.sin(psi), np.cos(psi)
    zero = np.zeros_like(psi)
    return np.stack([s, zero, c], -1), np.stack([c, zero, -s], -1)


def _minjerk(x: float) -> float:
    """Scalar `plan.minjerk` (the frame loop is plain Python floats)."""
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
