"""AMASS reader: formats, frame rates (stride and slerp resampling), bad files, protocol 1.

`make_amass_tree` fabricates a small AMASS tree with files named as in the protocol-1 lists;
tests/test_prepare.py reuses it.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from bodiff_jax.data import amass
from bodiff_jax.data.amass import AmassFormatError, SkipSequence, load_amass_sequence


def smooth_motion(n: int, num_joints: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Smooth random (n, num_joints*3) axis-angle poses (|angle| < ~0.6 rad) and (n, 3) trans."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 1.0, n)[:, None]
    freq = rng.uniform(0.5, 2.0, size=(1, num_joints * 3))
    phase = rng.uniform(0, 2 * np.pi, size=(1, num_joints * 3))
    poses = 0.3 * np.sin(2 * np.pi * freq * t + phase)
    poses[:, :3] += np.array([np.pi / 2, 0.0, 0.0])  # root: AMASS Z-up world, standing
    trans = np.concatenate([0.5 * t, 0.1 * np.sin(3 * t), 0.9 + 0.02 * np.cos(5 * t)], axis=1)
    return poses, trans


def write_npz(path: Path, **arrays) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, **arrays)
    return path


def amass_file(
    path: Path,
    n: int,
    fps: float,
    *,
    width: int = 156,
    seed: int = 0,
    rate_key: str = "mocap_framerate",
    gender=None,
) -> Path:
    gender = np.asarray("male") if gender is None else gender
    poses, trans = smooth_motion(n, width // 3, seed)
    return write_npz(
        path,
        poses=poses,
        trans=trans,
        betas=np.zeros(16),
        dmpls=np.zeros((n, 8)),
        gender=gender,
        **{rate_key: np.asarray(float(fps))},
    )


# name -> what it is (names from the shipped protocol-1 lists)
TREE = {
    "CMU/142/142_04_poses.npz": "60 fps, 90 frames (train)",
    "CMU/142/142_09_poses.npz": "NaN poses (train)",
    "CMU/142/142_22_poses.npz": "no poses (train)",
    "CMU/22_23_Rory/shape.npz": "shape file (train)",
    "BioMotionLab_NTroje/rub098/0029_jumping2_poses.npz": "100 fps, 120 frames (train)",
    "BioMotionLab_NTroje/rub098/0023_throwing_hard2_poses.npz": "corrupt (train)",
    "MPI_HDM05/dg/HDM_dg_03-04_02_120_poses.npz": "SMPL-X 165, mocap_frame_rate 120 (train)",
    "CMU/142/142_19_poses.npz": "120 fps, 130 frames (test)",
    "BioMotionLab_NTroje/rub098/0004_motorcycle_poses.npz": "60 fps, 30 frames: short (test)",
    "MPI_HDM05/dg/HDM_dg_05-02_01_120_poses.npz": "120 fps, 101 frames, gender bytes (test)",
}
GOOD_TRAIN = [
    "MPI_HDM05/dg/HDM_dg_03-04_02_120_poses.npz",
    "BioMotionLab_NTroje/rub098/0029_jumping2_poses.npz",
    "CMU/142/142_04_poses.npz",
]  # protocol order: HDM05, BMLrub, CMU
GOOD_TEST = ["MPI_HDM05/dg/HDM_dg_05-02_01_120_poses.npz", "CMU/142/142_19_poses.npz"]


def make_amass_tree(root: Path) -> Path:
    """A fabricated AMASS root with the files of TREE."""
    r = Path(root)
    amass_file(r / "CMU/142/142_04_poses.npz", 90, 60, seed=1)
    poses, trans = smooth_motion(80, 52, 2)
    poses[10, 7] = np.nan
    write_npz(
        r / "CMU/142/142_09_poses.npz",
        poses=poses,
        trans=trans,
        mocap_framerate=np.asarray(60.0),
        gender=np.asarray("male"),
    )
    write_npz(r / "CMU/142/142_22_poses.npz", betas=np.zeros(16), gender=np.asarray("male"))
    write_npz(r / "CMU/22_23_Rory/shape.npz", betas=np.zeros(16), gender=np.asarray("male"))
    amass_file(r / "BioMotionLab_NTroje/rub098/0029_jumping2_poses.npz", 120, 100, seed=3)
    good = io.BytesIO()
    np.savez(
        good,
        **dict(zip(("poses", "trans"), smooth_motion(100, 52, 4))),
        mocap_framerate=np.asarray(120.0),
    )
    bad = r / "BioMotionLab_NTroje/rub098/0023_throwing_hard2_poses.npz"
    bad.write_bytes(good.getvalue()[: len(good.getvalue()) // 2])  # truncated download
    amass_file(
        r / "MPI_HDM05/dg/HDM_dg_03-04_02_120_poses.npz",
        140,
        120,
        width=165,
        seed=5,
        rate_key="mocap_frame_rate",
        gender=np.asarray(b"female"),
    )
    amass_file(r / "CMU/142/142_19_poses.npz", 130, 120, seed=6)
    amass_file(r / "BioMotionLab_NTroje/rub098/0004_motorcycle_poses.npz", 30, 60, seed=7)
    amass_file(
        r / "MPI_HDM05/dg/HDM_dg_05-02_01_120_poses.npz",
        101,
        120,
        seed=8,
        gender=np.asarray([b"male"]),
    )
    return r


@pytest.fixture(scope="module")
def tree(tmp_path_factory):
    return make_amass_tree(tmp_path_factory.mktemp("amass"))


def test_tree_names_are_protocol1_names():
    listed = set(amass.protocol1_relpaths("train")) | set(amass.protocol1_relpaths("test"))
    assert set(TREE) <= listed


def test_strides_120_and_60(tree):
    src = np.load(tree / "CMU/142/142_19_poses.npz")
    seq = load_amass_sequence(tree / "CMU/142/142_19_poses.npz")
    assert seq.source_fps == 120 and seq.fps == 60 and seq.source_frames == 130
    np.testing.assert_array_equal(seq.poses, src["poses"][::2])
    np.testing.assert_array_equal(seq.trans, src["trans"][::2])
    assert seq.poses.shape == (65, 156) and seq.body_pose.shape == (65, 22, 3)
    src60 = np.load(tree / "CMU/142/142_04_poses.npz")
    seq60 = load_amass_sequence(tree / "CMU/142/142_04_poses.npz")
    np.testing.assert_array_equal(seq60.poses, src60["poses"])
    assert seq60.gender == "male"


def test_smplx_frame_rate_key_and_gender_bytes(tree):
    seq = load_amass_sequence(tree / "MPI_HDM05/dg/HDM_dg_03-04_02_120_poses.npz")
    assert seq.poses.shape == (70, 165) and seq.gender == "female" and seq.source_fps == 120
    seq = load_amass_sequence(tree / "MPI_HDM05/dg/HDM_dg_05-02_01_120_poses.npz")
    assert seq.gender == "male" and seq.num_frames == 51  # ceil(101 / 2)


@pytest.mark.parametrize("width", [72, 66])
def test_smpl_and_body_only_widths(tmp_path, width):
    seq = load_amass_sequence(amass_file(tmp_path / "a_poses.npz", 20, 60, width=width))
    assert seq.poses.shape == (20, width)


def test_100fps_is_resampled(tree):
    seq = load_amass_sequence(tree / "BioMotionLab_NTroje/rub098/0029_jumping2_poses.npz")
    # 120 frames at 100 fps last 1.19 s -> frames at 0, 1/60, ... 71/60 s
    assert seq.source_fps == 100 and seq.num_frames == 72 and seq.poses.shape[1] == 156


def test_constant_angular_velocity_resampled_matches_analytic(tmp_path):
    # A rotation about a fixed axis at constant angular velocity is a geodesic: slerp between
    # samples is exact, so resampling 100 -> 60 fps must reproduce it at the new times.
    n, omega = 101, 4.0  # 1 s; 4 rad/s passes through angle pi (axis-angle wraps)
    axis = np.array([1.0, 2.0, -0.5]) / np.linalg.norm([1.0, 2.0, -0.5])
    t = np.arange(n) / 100.0
    poses = np.zeros((n, 156))
    poses[:, :3] = Rotation.from_rotvec(axis[None] * omega * t[:, None]).as_rotvec()
    poses[:, 3:6] = axis * 0.5 * t[:, None] * 2.0  # joint 1: 1 rad/s, no wrap
    trans = np.stack([t, 2 * t, -t], axis=1)
    path = write_npz(
        tmp_path / "spin_poses.npz", poses=poses, trans=trans, mocap_framerate=np.asarray(100.0)
    )
    seq = load_amass_sequence(path)
    t60 = np.arange(61) / 60.0
    assert seq.num_frames == 61
    want = Rotation.from_rotvec(axis[None] * omega * t60[:, None])
    got = Rotation.from_rotvec(seq.poses[:, :3])
    # float64 slerp/axis-angle round trip: ~1e-15 rad per op; 1e-9 leaves margin
    assert np.max((want.inv() * got).magnitude()) < 1e-9
    np.testing.assert_allclose(seq.poses[:, 3:6], axis * t60[:, None], atol=1e-9)  # same margin
    np.testing.assert_allclose(seq.trans, np.stack([t60, 2 * t60, -t60], 1), atol=1e-12)


@pytest.mark.parametrize(
    "fps,n,expected", [(250, 251, 61), (30, 31, 61), (59.94, 100, 100), (240, 41, 11)]
)
def test_other_rates(tmp_path, fps, n, expected):
    path = amass_file(tmp_path / "r_poses.npz", n, fps)
    seq = load_amass_sequence(path)
    # expected = floor((n - 1) * 60 / fps) + 1
    assert seq.num_frames == expected and np.isfinite(seq.poses).all()
    if fps == 240:  # an integer multiple of 60 is a plain stride
        np.testing.assert_array_equal(seq.poses, np.load(path)["poses"][::4])


@pytest.mark.parametrize(
    "rel,reason",
    [("CMU/22_23_Rory/shape.npz", "shape.npz"), ("CMU/142/142_22_poses.npz", "no 'poses'")],
)
def test_skipped_files(tree, rel, reason):
    with pytest.raises(SkipSequence, match=reason) as info:
        load_amass_sequence(tree / rel)
    assert info.value.path.endswith(rel) and isinstance(info.value, ValueError)


def test_corrupt_file(tree, tmp_path):
    rel = "BioMotionLab_NTroje/rub098/0023_throwing_hard2_poses.npz"
    with pytest.raises(AmassFormatError, match="0023_throwing_hard2") as info:
        load_amass_sequence(tree / rel)
    assert isinstance(info.value, ValueError)
    (tmp_path / "garbage.npz").write_bytes(b"\x00not an archive" * 10)
    (tmp_path / "empty.npz").write_bytes(b"")
    np.save(tmp_path / "plain.npy", np.zeros(3))
    for name in ("garbage.npz", "empty.npz", "plain.npy", "absent.npz"):
        with pytest.raises(AmassFormatError, match=name):
            load_amass_sequence(tmp_path / name)
    # intact archive directory, damaged array bytes: the CRC check catches it on read
    path = amass_file(tmp_path / "crc_poses.npz", 50, 60)
    data = bytearray(path.read_bytes())
    data[2000:2008] = b"\xff" * 8  # inside poses.npy (50 x 156 float64 = 62 kB, stored first)
    path.write_bytes(bytes(data))
    with pytest.raises(AmassFormatError, match=r"crc_poses.npz \(key 'poses'\).*CRC"):
        load_amass_sequence(path)


def test_nan_and_inf(tree, tmp_path):
    with pytest.raises(AmassFormatError, match=r"'poses'.*first at frame 10"):
        load_amass_sequence(tree / "CMU/142/142_09_poses.npz")
    poses, trans = smooth_motion(10, 52, 0)
    trans[3, 1] = np.inf
    path = write_npz(
        tmp_path / "inf_poses.npz", poses=poses, trans=trans, mocap_framerate=np.asarray(60.0)
    )
    with pytest.raises(AmassFormatError, match=r"inf_poses.npz \(key 'trans'\)"):
        load_amass_sequence(path)


@pytest.mark.parametrize(
    "change,key",
    [
        ({"poses": np.zeros((10, 100))}, "poses"),
        ({"poses": np.zeros(156)}, "poses"),
        ({"trans": np.zeros((10, 2))}, "trans"),
        ({"trans": np.zeros((9, 3))}, "trans"),
        ({"poses": np.array(["a"] * 10)}, "poses"),
        ({"mocap_framerate": None}, "mocap_framerate"),
        ({"mocap_framerate": np.asarray(-5.0)}, "mocap_framerate"),
        ({"mocap_framerate": np.asarray([60.0, 60.0])}, "mocap_framerate"),
        ({"trans": None}, "trans"),
    ],
)
def test_bad_arrays_name_the_key(tmp_path, change, key):
    poses, trans = smooth_motion(10, 52, 0)
    arrays = {"poses": poses, "trans": trans, "mocap_framerate": np.asarray(60.0)}
    arrays.update(change)
    arrays = {k: v for k, v in arrays.items() if v is not None}
    path = write_npz(tmp_path / "bad_poses.npz", **arrays)
    with pytest.raises(AmassFormatError, match=f"bad_poses.npz \\(key '{key}'\\)") as info:
        load_amass_sequence(path)
    assert info.value.key == key


def test_unknown_frame_rate_key_lists_keys(tmp_path):
    poses, trans = smooth_motion(10, 52, 0)
    path = write_npz(tmp_path / "x_poses.npz", poses=poses, trans=trans, fps=np.asarray(60.0))
    with pytest.raises(AmassFormatError, match="mocap_frame_rate.*'fps'"):
        load_amass_sequence(path)


@pytest.mark.parametrize(
    "gender,expected",
    [
        (np.asarray("female"), "female"),
        (np.asarray(b"male"), "male"),
        (np.asarray([b"neutral"]), "neutral"),
        (np.array([b"m", b"a", b"l", b"e"]), "male"),
    ],
)
def test_gender_forms(tmp_path, gender, expected):
    seq = load_amass_sequence(amass_file(tmp_path / "g_poses.npz", 5, 60, gender=gender))
    assert seq.gender == expected


def test_protocol1_lists_and_resolution(tmp_path):
    assert len(amass.protocol1_split("CMU", "test")) == 208
    assert len(amass.protocol1_split("BMLrub", "train")) == 2754  # alias of the later release
    assert amass.protocol1_split("MPI_HDM05", "test")[0].startswith("MPI_HDM05/dg/")
    with pytest.raises(ValueError, match="subset"):
        amass.protocol1_split("KIT", "train")
    with pytest.raises(ValueError, match="split"):
        amass.protocol1_split("CMU", "val")
    files = [amass.resolve_amass_path(tmp_path, p) for p in amass.protocol1_relpaths("test")]
    assert len(files) == 22 + 307 + 208
    assert files[0] == tmp_path / amass.protocol1_split("MPI_HDM05", "test")[0]
    (tmp_path / "BMLrub").mkdir()  # later AMASS release folder name
    files = [amass.resolve_amass_path(tmp_path, p) for p in amass.protocol1_relpaths("test")]
    assert files[22] == tmp_path / "BMLrub/rub098/0004_motorcycle_poses.npz"


def test_missing_split_file(tmp_path):
    with pytest.raises(ValueError, match="train_split.txt"):
        amass.read_split_file(tmp_path / "train_split.txt")
