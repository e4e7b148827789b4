"""Independent references for the numerical core: each test recomputes a quantity from its
textbook or paper formula (NumPy / scipy, sharing no code with bodiff_jax beyond the function
under test) or from a value worked by hand, so that a plausible wrong implementation fails.

- DDIM (Song, Meng & Ermon 2021, eq. 12 and 16) at eta 0, 0.5 and 1 against the fused sampler.
- The Gaussian smoother against a direct NumPy convolution, scipy.ndimage and Gram-Schmidt.
- The cosine schedule against Nichol & Dhariwal (2021) eq. 17.
- AvatarPoser's loss terms worked by hand, and its weighting.
- BVH Euler angles against scipy's intrinsic Rotation.as_euler / from_euler.
- geometry_np against scipy.spatial.transform.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import ndimage
from scipy.spatial.transform import Rotation, Slerp

from bodiff_jax import models
from bodiff_jax.io import export
from bodiff_jax.geometry import geometry_np
from bodiff_jax.training import losses
from bodiff_jax.geometry import skeleton
from bodiff_jax.inference import smoothing
from bodiff_jax.diffusion import sampler as SM
from bodiff_jax.diffusion import schedule as S
from bodiff_jax.models import AvatarPoserConfig

ORDERS = ("XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX")


# --------------------------------------------------------------------------- DDIM


def _ddim_abar(steps: int) -> np.ndarray:
    """abar at the kept timesteps of "ddim{steps}" over DDPM's linear betas (T = 1000),
    straight from Ho et al. (beta 1e-4 .. 0.02) and the stride-1000/steps grid."""
    abar = np.cumprod(1.0 - np.linspace(1e-4, 0.02, 1000))
    return abar[np.arange(0, 1000, 1000 // steps)]


def _ddim_model_np(x, t):
    """The test denoiser in NumPy: eps_hat of (W, J, C) windows, frames mixed by their mean."""
    ctx = x.mean(axis=0, keepdims=True)
    return np.tanh(0.7 * x + 0.3 * ctx + 1e-3 * t)


def _ddim_model(x, t, s):
    del s
    t = jnp.broadcast_to(jnp.reshape(t, (-1,)), (x.shape[0],)).astype(x.dtype)[:, None, None, None]
    ctx = x.mean(axis=1, keepdims=True)
    return jnp.tanh(0.7 * x + 0.3 * ctx + 1e-3 * t)


def ddim_reference(x_init, steps, eta, noise):
    """DDIM's generative step (Song et al. eq. 12) in float64:
    x_{t-1} = sqrt(a_prev) x0 + sqrt(1 - a_prev - sigma^2) eps + sigma z with eq. 16's
    sigma = eta sqrt((1 - a_prev) / (1 - a_t)) sqrt(1 - a_t / a_prev); x0 from eps and clipped
    to [-1, 1], eps re-derived from the clipped x0 (improved-diffusion's ddim_sample)."""
    abar = _ddim_abar(steps)
    tmap = np.arange(0, 1000, 1000 // steps)
    x = np.asarray(x_init, np.float64)
    for p in range(steps):
        i = steps - 1 - p
        a_t = abar[i]
        a_prev = abar[i - 1] if i > 0 else 1.0
        eps = _ddim_model_np(x, tmap[i])
        x0 = np.clip((x - math.sqrt(1 - a_t) * eps) / math.sqrt(a_t), -1.0, 1.0)
        eps = (x - math.sqrt(a_t) * x0) / math.sqrt(1 - a_t)
        sigma = eta * math.sqrt((1 - a_prev) / (1 - a_t)) * math.sqrt(1 - a_t / a_prev)
        x = math.sqrt(a_prev) * x0 + math.sqrt(1 - a_prev - sigma**2) * eps + sigma * noise(p)
    return x


@pytest.mark.parametrize("eta", [0.0, 0.5, 1.0])
def test_ddim_sampler_matches_the_ddim_paper_at_every_eta(eta):
    steps, w, j, c = 20, 12, 4, 6
    seed = 11
    key = jax.random.PRNGKey(seed)
    x_init = np.random.default_rng(seed).normal(size=(w, j, c)).astype(np.float32)
    sched = S.sampling_schedule(S.DiffusionConfig(), steps)
    opts = SM.StepOptions(rule="ddim", num_reverse=steps, eta=eta, learn_sigma=False, window=w)
    got = jax.jit(SM.sample_fused, static_argnums=(0, 8))(
        _ddim_model, sched, jnp.asarray(x_init), jnp.zeros((w, 54)), jnp.zeros(1, jnp.int32),
        jnp.ones(1), jnp.ones(w), key, opts)

    def noise(p):  # the sampler's documented per-step noise: normal(fold_in(key, p))
        return np.asarray(jax.random.normal(jax.random.fold_in(key, p), (w, j, c)), np.float64)

    want = ddim_reference(x_init, steps, eta, noise)
    # float32 tables and arithmetic over 20 steps: measured gap 1.5e-6 .. 2.6e-6; a halved
    # sigma moves these samples by 1.6 (eta 0.5 and 1)
    np.testing.assert_allclose(np.asarray(got), want, atol=2e-5, err_msg=f"seed {seed}")


def test_ddim_sigma_at_eta_1_is_the_posterior_variance():
    # eq. 16 with eta = 1 gives DDPM's beta_tilde_t = (1 - a_prev) / (1 - a_t) * beta_t for the
    # respaced beta_t = 1 - a_t / a_prev (Song et al. section 4.1)
    steps = 50
    abar = _ddim_abar(steps)
    prev = np.append(1.0, abar[:-1])
    sigma2 = (1 - prev) / (1 - abar) * (1 - abar / prev)
    sched = S.sampling_schedule(S.DiffusionConfig(), steps)
    np.testing.assert_allclose(np.asarray(sched.posterior_variance), sigma2, rtol=1e-5)  # f32
    x = jnp.asarray(np.random.default_rng(3).normal(size=(1, 5, 2, 6)), jnp.float32)
    out = jnp.zeros((1, 5, 2, 6))
    for i in (1, 10, 49):
        for eta in (0.5, 1.0):
            opts = SM.StepOptions(rule="ddim", num_reverse=steps, eta=eta, learn_sigma=False,
                                  window=5, clip_x0=False)
            _, var = SM.step_proposal(sched, x, jnp.asarray([i]), out, opts)
            # float32: 1 - abar_t / abar_prev cancels (ulp 6e-8 against 1 - ratio ~ 4e-3 at
            # i = 1), ~2e-4 relative; a halved sigma is 75% off
            np.testing.assert_allclose(np.asarray(var).ravel()[0], eta**2 * sigma2[i], rtol=1e-3)


# --------------------------------------------------------------------------- smoothing


def _gram_schmidt_np(d6):
    a1, a2 = d6[..., :3], d6[..., 3:]
    b1 = a1 / np.linalg.norm(a1, axis=-1, keepdims=True)
    a2 = a2 - np.sum(b1 * a2, axis=-1, keepdims=True) * b1
    b2 = a2 / np.linalg.norm(a2, axis=-1, keepdims=True)
    return np.concatenate([b1, b2], axis=-1)


def _noisy_6d_track(t, j, seed):
    rng = np.random.default_rng(seed)
    aa = np.cumsum(rng.normal(scale=0.05, size=(t, j, 3)), axis=0)
    rot = Rotation.from_rotvec(aa.reshape(-1, 3)).as_matrix().reshape(t, j, 3, 3)
    d6 = np.concatenate([rot[..., :, 0], rot[..., :, 1]], axis=-1)
    return d6 + rng.normal(scale=0.05, size=d6.shape)


@pytest.mark.parametrize("sigma", [0.7, 1.0, 2.0])
def test_gaussian_kernel_is_the_sampled_normal_density(sigma):
    r = math.ceil(3 * sigma)  # the documented support: 3 sigma, rounded up
    n = np.arange(-r, r + 1)
    want = np.exp(-(n**2) / (2 * sigma**2)) / (sigma * math.sqrt(2 * math.pi))
    # normalising to sum 1 removes the 1 / (sigma sqrt(2 pi)) factor and the cut tails
    np.testing.assert_allclose(smoothing.gaussian_kernel(sigma), want / want.sum(), rtol=1e-12)


@pytest.mark.parametrize("sigma", [1.0, 2.0])
@pytest.mark.parametrize("frames", [17, 32, 37])  # a bucket edge, a full bucket, padding
def test_smooth_rotations_is_a_convolution_then_gram_schmidt(sigma, frames):
    seed = 5
    x = _noisy_6d_track(frames, 3, seed)
    r = math.ceil(3 * sigma)
    taps = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
    taps /= taps.sum()
    padded = np.pad(x, ((r, r), (0, 0), (0, 0)), mode="edge")  # edges: first / last frame
    conv = np.apply_along_axis(lambda v: np.convolve(v, taps, mode="valid"), 0, padded)
    # scipy's Gaussian filter (truncate 3 sigma, 'nearest' = edge padding) is the same sum
    np.testing.assert_allclose(
        ndimage.gaussian_filter1d(x, sigma, axis=0, mode="nearest", truncate=3.0), conv,
        atol=1e-12)
    want = _gram_schmidt_np(conv)
    got = np.asarray(smoothing.smooth_rotations(x.astype(np.float32), sigma))
    # float32 input and sums of <= 13 taps: measured 1.3e-7; a 5-tap box moves them by 0.03-0.06
    np.testing.assert_allclose(got, want, atol=1e-5, err_msg=f"seed {seed}")


# --------------------------------------------------------------------------- cosine schedule


def cosine_alpha_bar(num_timesteps, s=0.008):
    """Nichol & Dhariwal (2021) eq. 17: abar_t = f(t) / f(0), f(t) = cos^2((t/T + s)/(1 + s) pi/2)."""
    t = np.arange(num_timesteps + 1) / num_timesteps
    f = np.cos((t + s) / (1 + s) * np.pi / 2) ** 2
    return f / f[0]


@pytest.mark.parametrize("steps", [10, 1000])
def test_cosine_betas_follow_nichol_dhariwal(steps):
    abar = cosine_alpha_bar(steps)
    want = np.minimum(1 - abar[1:] / abar[:-1], 0.999)  # eq. 17's betas, clipped at 0.999
    got = S.cosine_betas(steps)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-15)  # both float64
    sched = S.make_schedule(S.DiffusionConfig(num_timesteps=steps, schedule="cosine"))
    # the schedule's abar is the product of the clipped betas: abar itself except at the
    # last step, where f(T) = 0 and the clip leaves abar_T = 0.001 abar_{T-1}
    want_abar = np.append(abar[1:-1], abar[-2] * 0.001)
    np.testing.assert_allclose(np.asarray(sched.alphas_cumprod), want_abar, rtol=2e-5,
                               atol=1e-12)  # float32 tables


def test_cosine_schedule_hand_values():
    # T = 1000, s = 0.008: abar at t = T/2 is cos^2(0.508/1.008 pi/2) / cos^2(0.008/1.008 pi/2)
    mid = math.cos(0.508 / 1.008 * math.pi / 2) ** 2 / math.cos(0.008 / 1.008 * math.pi / 2) ** 2
    # = cos^2(0.791631) / cos^2(0.012467) = 0.493767 / 0.999845 = 0.493844 (worked by hand)
    assert mid == pytest.approx(0.493844, abs=1e-6)
    abar = np.cumprod(S.cosine_betas(1000) * -1 + 1)
    assert abar[499] == pytest.approx(mid, rel=1e-12)
    betas = S.cosine_betas(1000)
    assert betas[-1] == 0.999  # f(1) = cos^2(pi/2) = 0: beta_T = 1, clipped
    # beta_0 = 1 - f(1/T)/f(0) ~ 4.1e-5, far below the linear schedule's 1e-4
    f = lambda u: math.cos((u + 0.008) / 1.008 * math.pi / 2) ** 2
    assert betas[0] == pytest.approx(1 - f(1e-3) / f(0.0), rel=1e-12)
    assert betas[0] == pytest.approx(4.1e-5, rel=0.05)


# --------------------------------------------------------------------------- AvatarPoser loss


def _rest_positions(offsets):
    pos = np.zeros((22, 3))
    for jnt, p in enumerate(skeleton.SMPL_PARENTS):
        pos[jnt] = offsets[jnt] if p < 0 else pos[p] + offsets[jnt]
    return pos


def _fk_np(local_6d, offsets):
    """Root-relative FK in NumPy from 6D (Gram-Schmidt), parents before children."""
    mats = np.zeros(local_6d.shape[:-1] + (3, 3))
    d6 = _gram_schmidt_np(local_6d)
    mats[..., :, 0], mats[..., :, 1] = d6[..., :3], d6[..., 3:]
    mats[..., :, 2] = np.cross(d6[..., :3], d6[..., 3:])
    glob = np.zeros_like(mats)
    pos = np.zeros(local_6d.shape[:-1] + (3,))
    for jnt, p in enumerate(skeleton.SMPL_PARENTS):
        if p < 0:
            glob[..., jnt, :, :], pos[..., jnt, :] = mats[..., jnt, :, :], offsets[jnt]
        else:
            glob[..., jnt, :, :] = glob[..., p, :, :] @ mats[..., jnt, :, :]
            pos[..., jnt, :] = pos[..., p, :] + np.einsum("...ij,j->...i", glob[..., p, :, :],
                                                          offsets[jnt])
    return pos


IDENTITY_6D = np.array([1.0, 0, 0, 0, 1, 0])


def test_pose_loss_terms_of_a_quarter_turn_of_the_root_by_hand():
    offsets = skeleton.default_rest_offsets().astype(np.float64)
    target = np.tile(IDENTITY_6D, (22, 1))
    pred = target.copy()
    pred[0] = [0, 1, 0, -1, 0, 0]  # Rz(90 deg): columns (0, 1, 0) and (-1, 0, 0)
    terms = jax.jit(losses.pose_loss_terms)(jnp.asarray(pred[None], jnp.float32),
                                           jnp.asarray(target[None], jnp.float32))
    # the root's 6D differs by 1 in 4 of 6 entries; the other joints not at all
    assert float(terms["orient_l1"]) == pytest.approx(4 / 6, rel=1e-6)
    assert float(terms["rot_l1"]) == 0.0
    # every joint at rest position p turns about the pelvis: (x, y, z) -> (-y, x, z), so the
    # error of joint j is (-y - x, x - y, 0) with (x, y) = p_j - p_pelvis
    rel = _rest_positions(offsets) - offsets[0]
    err = np.stack([-rel[:, 1] - rel[:, 0], rel[:, 0] - rel[:, 1], np.zeros(22)], -1)
    # float32 FK of metre-scale positions: ~1e-7 m
    assert float(terms["pos_l1_m"]) == pytest.approx(np.abs(err).mean(), abs=1e-6)
    # |(-y - x, x - y)| = sqrt(2) |(x, y)|: the mean joint distance in cm
    want_cm = 100 * math.sqrt(2) * np.linalg.norm(rel[:, :2], axis=-1).mean()
    assert float(terms["mpjpe_rootrel_cm"]) == pytest.approx(want_cm, abs=1e-4)


def test_avatarposer_loss_is_the_weighted_sum_of_independent_terms():
    cfg = AvatarPoserConfig.tiny(window=8, predict="sequence", orient_weight=0.3,
                                 rot_weight=0.7, pos_weight=1.9)
    seed = 4
    rng = np.random.default_rng(seed)
    params = models.init_params(jax.random.PRNGKey(seed), cfg)
    target = np.tile(IDENTITY_6D, (2, 8, 22, 1)) + rng.normal(scale=0.2, size=(2, 8, 22, 6))
    sparse = rng.normal(size=(2, 8, 54))
    batch = {"x0": jnp.asarray(target, jnp.float32), "sparse": jnp.asarray(sparse, jnp.float32)}
    loss, terms = jax.jit(losses.avatarposer_loss, static_argnums=1)(params, cfg, batch)
    pred = np.asarray(models.regress(params, cfg, batch["sparse"]), np.float64)
    tgt = np.asarray(batch["x0"], np.float64)
    offsets = skeleton.default_rest_offsets().astype(np.float64)
    orient = np.abs(pred[..., 0, :] - tgt[..., 0, :]).mean()
    rot = np.abs(pred[..., 1:, :] - tgt[..., 1:, :]).mean()
    pos = np.abs(_fk_np(pred, offsets) - _fk_np(tgt, offsets)).mean()
    # float32 network and FK against a float64 reference: ~1e-6 relative
    tol = {"rel": 1e-4, "abs": 1e-6}
    assert float(terms["orient_l1"]) == pytest.approx(orient, **tol)
    assert float(terms["rot_l1"]) == pytest.approx(rot, **tol)
    assert float(terms["pos_l1_m"]) == pytest.approx(pos, **tol)
    assert float(loss) == pytest.approx(0.3 * orient + 0.7 * rot + 1.9 * pos, **tol), seed


# --------------------------------------------------------------------------- Euler / BVH


@pytest.mark.parametrize("order", ORDERS)
def test_euler_angles_match_scipy_intrinsic(order):
    seed = 8
    rot = Rotation.random(200, random_state=seed)
    got = export.matrix_to_euler(rot.as_matrix(), order)
    # BVH's "Zrotation Xrotation Yrotation" is R = Rz Rx Ry: scipy's intrinsic (upper case)
    np.testing.assert_allclose(got, rot.as_euler(order), atol=1e-9, err_msg=f"seed {seed}")
    angles = np.random.default_rng(seed).uniform(-3, 3, (50, 3))
    angles[:, 1] /= 2.5  # middle angle inside (-pi/2, pi/2)
    np.testing.assert_allclose(export.euler_to_matrix(angles, order),
                               Rotation.from_euler(order, angles).as_matrix(), atol=1e-12)


def _bvh_motion(text):
    """(joint names in channel order, (T, channels) values) from a BVH file's text."""
    names, channels = [], []
    for line in text.split("MOTION")[0].splitlines():
        tok = line.split()
        if tok and tok[0] in ("ROOT", "JOINT"):
            names.append(tok[1])
        if tok and tok[0] == "CHANNELS":
            channels.append(tok[2:])
    rows = [r for r in text.split("MOTION")[1].splitlines()[3:] if r.strip()]
    return names, channels, np.array([[float(v) for v in r.split()] for r in rows])


@pytest.mark.parametrize("order", ["ZXY", "XYZ"])
def test_bvh_rotation_channels_are_scipy_euler_degrees(tmp_path, order):
    seed = 9
    t = 4
    rot = Rotation.random(t * 22, random_state=seed).as_matrix().reshape(t, 22, 3, 3)
    path = export.write_bvh(tmp_path / "m.bvh", rot, skeleton.default_rest_offsets(),
                            np.zeros((t, 3)), order=order)
    with open(path) as f:
        names, channels, values = _bvh_motion(f.read())
    assert channels[0][3:] == [f"{a}rotation" for a in order]
    col = 3  # after the root's three position channels
    for name, chans in zip(names, channels, strict=True):
        jnt = skeleton.JOINT_NAMES.index(name)
        rot_cols = [k for k, ch in enumerate(chans) if ch.endswith("rotation")]
        start = col + rot_cols[0] - (3 if chans[0].endswith("position") else 0)
        want = Rotation.from_matrix(rot[:, jnt]).as_euler(order, degrees=True)
        # the file prints 6 decimals; scipy and the export agree to 1e-9 deg before that
        np.testing.assert_allclose(values[:, start:start + 3], want, atol=2e-6,
                                   err_msg=f"{name} seed {seed}")
        col = start + 3


# --------------------------------------------------------------------------- geometry_np


def test_geometry_np_matches_scipy_rotations():
    seed = 12
    rot = Rotation.random(300, random_state=seed)
    quat_wxyz = rot.as_quat(scalar_first=True)
    mats, rotvec = rot.as_matrix(), rot.as_rotvec()
    tol = {"atol": 1e-12}  # float64 on both sides
    np.testing.assert_allclose(geometry_np.quaternion_to_matrix(quat_wxyz), mats, **tol)
    # scipy's canonical quaternion has w >= 0 as geometry_np's does
    q = geometry_np.matrix_to_quaternion(mats)
    canon = np.where(quat_wxyz[:, :1] < 0, -quat_wxyz, quat_wxyz)
    np.testing.assert_allclose(q, canon, **tol)
    np.testing.assert_allclose(geometry_np.axis_angle_to_matrix(rotvec), mats, **tol)
    np.testing.assert_allclose(geometry_np.matrix_to_axis_angle(mats), rotvec, atol=1e-9)
    np.testing.assert_allclose(geometry_np.axis_angle_to_quaternion(rotvec), canon, **tol)
    np.testing.assert_allclose(geometry_np.quaternion_to_axis_angle(quat_wxyz), rotvec,
                               atol=1e-9)  # angles near pi: atan2 of a small number
    np.testing.assert_allclose(geometry_np.rotation_angle(mats), rot.magnitude(), atol=1e-9)
    other = Rotation.random(300, random_state=seed + 1)
    np.testing.assert_allclose(geometry_np.geodesic_angle(mats, other.as_matrix()),
                               (rot.inv() * other).magnitude(), atol=1e-9)
    for axis, name in enumerate("xyz"):
        ang = np.linspace(-3, 3, 7)
        np.testing.assert_allclose(geometry_np.rot_axis(axis, ang),
                                   Rotation.from_euler(name, ang[:, None]).as_matrix(), **tol)


def test_geometry_np_slerp_and_mean_match_scipy():
    seed = 13
    r0, r1 = Rotation.random(2, random_state=seed)
    fracs = np.linspace(0, 1, 9)
    want = Slerp([0, 1], Rotation.concatenate([r0, r1]))(fracs).as_quat(scalar_first=True)
    got = geometry_np.quaternion_slerp(r0.as_quat(scalar_first=True)[None],
                                       r1.as_quat(scalar_first=True)[None], fracs)
    # a quaternion and its negative are the same rotation
    got = got * np.sign(np.sum(got * want, axis=-1, keepdims=True))
    np.testing.assert_allclose(got, want, atol=1e-12)
    spread = Rotation.random(40, random_state=seed)
    near = r0 * Rotation.from_rotvec(spread.as_rotvec() * 0.3)
    # scipy's mean (Markley's quaternion method) minimises the summed squared Frobenius
    # distance, as the SVD projection does: the same rotation
    np.testing.assert_allclose(geometry_np.rotation_mean(near.as_matrix()),
                               near.mean().as_matrix(), atol=1e-9)


def test_geometry_np_sixd_is_gram_schmidt():
    seed = 14
    d6 = np.random.default_rng(seed).normal(size=(100, 6))
    got = geometry_np.sixd_to_matrix(d6)
    want = _gram_schmidt_np(d6)
    np.testing.assert_allclose(got[..., :, 0], want[..., :3], atol=1e-12)
    np.testing.assert_allclose(got[..., :, 1], want[..., 3:], atol=1e-12)
    np.testing.assert_allclose(got[..., :, 2], np.cross(want[..., :3], want[..., 3:]), atol=1e-12)
    mats = Rotation.random(10, random_state=seed).as_matrix()
    np.testing.assert_allclose(geometry_np.matrix_to_sixd(mats),
                               np.concatenate([mats[..., :, 0], mats[..., :, 1]], -1), atol=0)


# --------------------------------------------------------------------------- diffusion loss


def _approx_cdf(x):  # improved-diffusion's tanh approximation of the standard normal CDF
    return 0.5 * (1.0 + np.tanh(math.sqrt(2.0 / math.pi) * (x + 0.044715 * x**3)))


def diffusion_loss_reference(x0, noise, t, eps_hat, v, T):
    """Improved DDPM's hybrid loss per example in float64 (Nichol & Dhariwal section 3.1):
    L_simple = |eps - eps_hat|^2 (mean over dims) plus the bound term in bits per dimension,
    KL(q(x_{t-1} | x_t, x0) || p(x_{t-1} | x_t)) at t > 0 and the discretised Gaussian NLL of
    x0 at t = 0, scaled by T / 1000; p's variance exp(f log beta + (1 - f) log beta_tilde),
    f = (v + 1) / 2, eq. 15."""
    betas = np.linspace(1e-4, 0.02, T) * (1000 / T)
    abar = np.cumprod(1 - betas)
    prev = np.append(1.0, abar[:-1])
    bt = betas * (1 - prev) / (1 - abar)
    log_bt = np.log(np.append(bt[1], bt[1:]))  # beta_tilde_0 = 0: clipped to beta_tilde_1
    out = []
    for b in range(len(t)):
        s = t[b]
        x_t = math.sqrt(abar[s]) * x0[b] + math.sqrt(1 - abar[s]) * noise[b]
        mse = np.mean((noise[b] - eps_hat[b]) ** 2)
        c1 = betas[s] * math.sqrt(prev[s]) / (1 - abar[s])
        c2 = (1 - prev[s]) * math.sqrt(1 - betas[s]) / (1 - abar[s])
        x0_hat = (x_t - math.sqrt(1 - abar[s]) * eps_hat[b]) / math.sqrt(abar[s])
        m_q, m_p = c1 * x0[b] + c2 * x_t, c1 * x0_hat + c2 * x_t
        f = (v[b] + 1) / 2
        lv_p = f * math.log(betas[s]) + (1 - f) * log_bt[s]
        if s > 0:
            lv_q = log_bt[s]
            kl = 0.5 * (-1 + lv_p - lv_q + np.exp(lv_q - lv_p) + (m_q - m_p) ** 2 * np.exp(-lv_p))
            vb = np.mean(kl) / math.log(2)
        else:
            inv = np.exp(-0.5 * lv_p)
            plus = _approx_cdf(inv * (x0[b] - m_p + 1 / 255))
            minus = _approx_cdf(inv * (x0[b] - m_p - 1 / 255))
            logp = np.where(x0[b] < -0.999, np.log(np.maximum(plus, 1e-12)),
                            np.where(x0[b] > 0.999, np.log(np.maximum(1 - minus, 1e-12)),
                                     np.log(np.maximum(plus - minus, 1e-12))))
            vb = -np.mean(logp) / math.log(2)
        out.append((mse, vb * T / 1000))
    return np.array(out)


def test_diffusion_training_loss_is_improved_ddpm_hybrid():
    T, seed = 100, 15
    rng = np.random.default_rng(seed)
    x0 = rng.uniform(-0.9, 0.9, size=(4, 5, 2, 3))
    noise = rng.normal(size=x0.shape)
    t = np.array([0, 5, 50, 99])

    def model_fn(x_t, t_orig, sparse):  # eps_hat and v from x_t and the original timestep
        del sparse
        tt = t_orig.astype(x_t.dtype)[:, None, None, None] / T
        return jnp.concatenate([0.8 * jnp.tanh(x_t) + 0.1 * tt, 0.6 * jnp.tanh(x_t - tt)], -1)

    sched = S.make_schedule(S.DiffusionConfig(num_timesteps=T))
    x_t = (np.sqrt(np.cumprod(1 - np.linspace(1e-4, 0.02, T) * 10))[t][:, None, None, None] * x0
           + np.sqrt(1 - np.cumprod(1 - np.linspace(1e-4, 0.02, T) * 10))[t][:, None, None, None]
           * noise)
    out = np.asarray(model_fn(jnp.asarray(x_t), jnp.asarray(t), None), np.float64)
    want = diffusion_loss_reference(x0, noise, t, out[..., :3], out[..., 3:], T)
    args = (model_fn, sched, jnp.asarray(x0, jnp.float32), None, jnp.asarray(t),
            jnp.asarray(noise, jnp.float32))
    got = losses.training_losses(*args)  # defaults: weights 1, learned sigma, eps
    # float32 against float64: measured 6e-7 relative; 2e-5 leaves room for other CPUs' maths
    tol = {"rtol": 2e-5, "atol": 1e-8}
    np.testing.assert_allclose(np.asarray(got["mse"]), want[:, 0], **tol, err_msg=f"seed {seed}")
    np.testing.assert_allclose(np.asarray(got["vb"]), want[:, 1], **tol)
    np.testing.assert_allclose(np.asarray(got["loss"]), want.sum(1), **tol)
    weighted = losses.training_losses(*args, mse_weight=0.3, vb_weight=2.0)
    np.testing.assert_allclose(np.asarray(weighted["loss"]), 0.3 * want[:, 0] + 2 * want[:, 1],
                               **tol)


def test_schedule_tables_are_ho_et_al():
    # Ho et al. (2020) eq. 4, 6, 7 from the linear betas, in float64 NumPy
    betas = np.linspace(1e-4, 0.02, 1000)
    alphas = 1 - betas
    abar = np.cumprod(alphas)
    prev = np.append(1.0, abar[:-1])
    var = betas * (1 - prev) / (1 - abar)
    want = {
        "betas": betas, "alphas_cumprod": abar, "alphas_cumprod_prev": prev,
        "sqrt_alphas_cumprod": np.sqrt(abar), "sqrt_one_minus_alphas_cumprod": np.sqrt(1 - abar),
        "sqrt_recip_alphas_cumprod": 1 / np.sqrt(abar),
        "sqrt_recipm1_alphas_cumprod": np.sqrt((1 - abar) / abar),
        "posterior_variance": var,
        "posterior_log_variance_clipped": np.log(np.append(var[1], var[1:])),
        "posterior_mean_coef1": np.sqrt(prev) * betas / (1 - abar),
        "posterior_mean_coef2": np.sqrt(alphas) * (1 - prev) / (1 - abar),
        "log_betas": np.log(betas),
    }
    sched = S.make_schedule(S.DiffusionConfig())
    for name, val in want.items():
        # float32 tables: 1 ulp relative (6e-8), a few near abar ~ 0 where 1/abar is large
        np.testing.assert_allclose(np.asarray(getattr(sched, name)), val, rtol=3e-6,
                                   err_msg=name)
    assert np.asarray(sched.timestep_map).tolist() == list(range(1000))
