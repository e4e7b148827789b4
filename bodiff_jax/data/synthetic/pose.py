"""Whole-body posing of the synthetic motion generator (private).

`pose_body` sets the pelvis height as high as the planted feet (`body.footsteps`) allow,
and solves the legs and arms by closed-form two-bone IK (knees and elbows are 1-DOF hinges,
so they bend one way only), with the spine, neck and head from the posture channels. World
frame here: SMPL's, Y up.
"""

from __future__ import annotations

import numpy as np

from bodiff_jax.geometry import geometry_np as gnp
from bodiff_jax.data.synthetic import plan
from bodiff_jax.data.synthetic import rig
from bodiff_jax.data.synthetic.body import SIDES, heading_axes, lower_envelope
from bodiff_jax.geometry.skeleton import rest_joints_from_offsets

LEFT, RIGHT = 0, 1
_BALLS, _ANKLES, _KNEES, _HIPS = (10, 11), (7, 8), (4, 5), (1, 2)


def _bump(u):
    return np.where(np.isnan(u), 0.0, np.sin(np.pi * np.nan_to_num(u)) ** 2)


class Rig:
    """Skeleton constants: offsets (22, 3), rest joints, hinge solvers for legs and arms."""

    def __init__(self, offsets, parents):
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
