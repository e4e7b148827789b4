"""The bundled synthetic motion set: procedural full-body motion in the AMASS file layout.

The project's default data when no AMASS is given (the demo and the tests train on it). A
generator of human-like motion on the 22-joint SMPL skeleton with the default rest offsets
(docs/REFERENCE.md §2): idle with sway and weight shifts, walking and running at varied speeds with
turns and curved paths, side and backward steps, crouch/squat, reaching to random targets,
waving, looking around, picking up from the floor and jumping, chained by smooth blends, with
per-sequence variation of tempo, amplitude, posture and arm swing.

How it stays physical:
* footsteps are planned on the gait phase: a stance foot is pinned where it was put down
  (it cannot slide), a swing foot lands where the pelvis will be over it at mid-stance; the
  pelvis height is the highest the planted legs reach, which gives the gait's bob;
* legs and arms are solved by closed-form two-bone IK: knees and elbows are 1-DOF hinges
  (they bend one way only, within [0, 150 deg]), other joints come from bounded posture
  angles; heels lift where an ankle would over-bend (deep squats, push-off);
* bones are rigid (the pose is local rotations on fixed offsets), the feet stand on z = 0
  (the ground is the foot joints' height at rest), jumps follow ballistic flight.

Cost: about 10-12 s of one CPU core for the default set (280 sequences, 132k frames, 37 min of
motion, 52 MB compressed), generated in two processes on first use.

Why it is worth learning: the legs follow the walking phase, the path and the stepping
history, which the head and hands show only over time (head bob and sway, arm swing with a
random per-sequence phase offset and gain, arm actions that override the swing), and postures
such as crouching mix knee and hip bending in a per-segment ratio; so the lower body is not a
function of the current frame's trackers.

Files: AMASS SMPL+H layout (docs/REFERENCE.md §3): ``poses`` (N, 156) float64 axis-angle (root 0:3 in
the Z-up AMASS world, i.e. including the +90 deg X rotation from SMPL's Y-up, body 3:66, hands
zero), ``trans`` (N, 3) the pelvis position in metres (Z-up, the default body model has its
pelvis rest position at the origin), ``betas`` (16,) zeros, ``dmpls`` (N, 8) zeros,
``gender`` "male", ``mocap_framerate`` 60.0; plus ``activity`` (N,) int8 indices into
ACTIVITIES and ``foot_contact`` (N, 2) bool (left, right foot planted), which AMASS readers
ignore. A set is ``root/SYNTH/{train,test}/seq_XXXX_poses.npz`` with
``root/splits/{train,test}_split.txt`` listing relative paths, and ``root/manifest.json``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bodiff_jax import fileio
from bodiff_jax.data import synth_body, synth_plan
from bodiff_jax.data import synth_rig as rig
from bodiff_jax.data.synth_plan import ACTIVITIES
from bodiff_jax.skeleton import SMPL_PARENTS, default_rest_offsets

__all__ = [
    "ACTIVITIES",
    "GENERATOR_VERSION",
    "SyntheticConfig",
    "default_synthetic_root",
    "ensure_default_set",
    "generate_sequence",
    "write_synthetic_set",
]

GENERATOR_VERSION = 1
SUBSET = "SYNTH"
MANIFEST = "manifest.json"
DEFAULT_NUM_TRAIN, DEFAULT_NUM_TEST = 240, 40

# SMPL (Y up, +Z forward) -> AMASS world (Z up): +90 degrees about X, as real AMASS files hold
Y_UP_TO_Z_UP = rig.rot_x(np.pi / 2)

DEFAULT_ACTIVITY_WEIGHTS: tuple[tuple[str, float], ...] = (
    ("idle", 1.0), ("walk", 2.5), ("run", 1.0), ("side_step", 0.6), ("backward", 0.6),
    ("crouch", 0.7), ("reach", 0.9), ("wave", 0.6), ("look_around", 0.7), ("pick_up", 0.7),
    ("jump", 0.6),
)  # fmt: skip


@dataclasses.dataclass(frozen=True, kw_only=True)
class SyntheticConfig:
    """Settings of the generator.

    fps: frame rate of the written files (60 = AMASS protocol rate).
    min_seconds, max_seconds: sequence length range (uniform).
    activity_weights: (name, weight) pairs over ACTIVITIES; names left out get weight 0.
    walk_speed, run_speed: forward speed ranges in m/s.
    overlay_prob: chance that a walk / side-step / backward / idle segment carries an
      upper-body action (wave, look around, reach, hold) on top.
    transition_seconds: range of the blend length between two segments.
    """

    fps: float = 60.0
    min_seconds: float = 4.0
    max_seconds: float = 12.0
    activity_weights: tuple[tuple[str, float], ...] = DEFAULT_ACTIVITY_WEIGHTS
    walk_speed: tuple[float, float] = (0.6, 1.6)
    run_speed: tuple[float, float] = (2.3, 3.4)
    overlay_prob: float = 0.35
    transition_seconds: tuple[float, float] = (0.3, 0.7)

    def __post_init__(self):
        if not (np.isfinite(self.fps) and 10.0 <= self.fps <= 1000.0):
            raise ValueError(f"SyntheticConfig.fps = {self.fps}: expected 10..1000")
        if not (0.5 <= self.min_seconds <= self.max_seconds <= 600.0):
            raise ValueError(
                f"SyntheticConfig: need 0.5 <= min_seconds ({self.min_seconds}) <= "
                f"max_seconds ({self.max_seconds}) <= 600"
            )
        self.weights()  # validates names and values
        for name, lo_hi, lo, hi in (
            ("walk_speed", self.walk_speed, 0.3, 2.0),
            ("run_speed", self.run_speed, 2.3, 4.0),
        ):
            if len(lo_hi) != 2 or not (lo <= lo_hi[0] <= lo_hi[1] <= hi):
                raise ValueError(
                    f"SyntheticConfig.{name} = {lo_hi}: expected {lo} <= a <= b <= {hi}"
                )
        if not 0.0 <= self.overlay_prob <= 1.0:
            raise ValueError(f"SyntheticConfig.overlay_prob = {self.overlay_prob}: expected 0..1")
        lo, hi = self.transition_seconds
        if not 0.05 <= lo <= hi <= 2.0:
            raise ValueError(f"SyntheticConfig.transition_seconds = {self.transition_seconds}")

    def weights(self) -> np.ndarray:
        """(len(ACTIVITIES),) activity weights in ACTIVITIES order."""
        w = np.zeros(len(ACTIVITIES))
        for item in self.activity_weights:
            try:
                name, value = item
            except (TypeError, ValueError):
                raise ValueError(
                    f"SyntheticConfig.activity_weights: {item!r} is not a (name, weight) pair"
                ) from None
            if name not in ACTIVITIES:
                raise ValueError(
                    f"SyntheticConfig.activity_weights: unknown activity {name!r}; "
                    f"expected one of {ACTIVITIES}"
                )
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"SyntheticConfig.activity_weights: {name} weight {value} < 0")
            w[ACTIVITIES.index(name)] = float(value)
        if w.sum() <= 0:
            raise ValueError("SyntheticConfig.activity_weights: all weights are zero")
        return w


_RIG: synth_body.Rig | None = None


def _rig() -> synth_body.Rig:
    global _RIG
    if _RIG is None:
        _RIG = synth_body.Rig(default_rest_offsets(), SMPL_PARENTS)
    return _RIG


def _controls(ch, psi0, p0, dt, style):
    """Derived gait channels and the support path; ch is updated in place."""
    speed = np.hypot(ch["v_fwd"], ch["v_side"])
    g = synth_plan.smoothstep((speed - 1.9) / 0.4)  # 0 walk .. 1 run
    ch["speed"], ch["g"] = speed, g
    ch["m"] = np.clip(speed / 0.25, 0.0, 1.0)
    step_hz = style.tempo * (
        (1 - g) * (1.4 + 0.55 * np.minimum(speed, 2.0)) + g * (2.55 + 0.1 * speed)
    )
    # side steps: quicker, wider steps, so the trailing foot closes in without crossing over
    lateral = np.abs(ch["v_side"]) / np.maximum(speed, 1e-6) * ch["m"]
    ch["f_stride"] = 0.5 * step_hz * (1.0 + 0.35 * lateral)
    duty = (1 - g) * (0.62 - 0.04 * np.minimum(speed, 2.0)) + g * 0.36
    ch["swing"] = 1.0 - duty
    ch["heel_max"] = style.heel_off * (0.6 + 0.4 * np.minimum(speed / 1.5, 1.0)) + 0.1 * g
    ch["width"] = style.width * (1.0 - 0.4 * g) * (1.0 + 0.5 * lateral)
    psi = psi0 + np.concatenate([[0.0], np.cumsum(ch["yaw_rate"][:-1])]) * dt
    fwd, left = synth_body.heading_axes(psi)
    vel = ch["v_fwd"][:, None] * fwd + ch["v_side"][:, None] * left
    path = np.concatenate([np.zeros((1, 3)), np.cumsum(vel[:-1], 0) * dt])
    # feet land a little short of the symmetric spot (against the direction of travel): the
    # landing leg reaches less far, the push-off leg gains that back with its heel lift
    ch["lead"] = (
        -(0.03 + 0.03 * g)[:, None] * ch["m"][:, None] * vel / np.maximum(speed, 1e-6)[:, None]
    )
    disp = np.cumsum(np.concatenate([[0.0], np.diff(ch["jump_disp"])])[:, None] * fwd, axis=0)
    return path + disp + p0, psi


def generate_sequence(seed: int, config: SyntheticConfig | None = None) -> dict:
    """One synthetic sequence, a pure function of (seed, config).

    Returns a dict in the AMASS .npz layout: poses (N, 156) float64, trans (N, 3) float64,
    betas (16,), dmpls (N, 8), gender "male", mocap_framerate (config.fps), plus
    activity (N,) int8 (indices into ACTIVITIES) and foot_contact (N, 2) bool.
    """
    return _generate(seed, config)


def _generate(seed, config, *, style_overrides: dict | None = None) -> dict:
    """generate_sequence, optionally with some per-sequence Style fields replaced (a hook for
    tests that change one hidden factor and keep everything else)."""
    config = SyntheticConfig() if config is None else config
    if not isinstance(config, SyntheticConfig):
        raise TypeError(f"config must be a SyntheticConfig, got {type(config).__name__}")
    seed = int(seed)
    if seed < 0:
        raise ValueError(f"seed = {seed}: expected a non-negative integer")
    ss_plan, ss_chan, ss_gait, ss_body = np.random.SeedSequence([seed, GENERATOR_VERSION]).spawn(4)
    rng = np.random.default_rng(ss_plan)
    dt = 1.0 / config.fps
    n = max(2, round(rng.uniform(config.min_seconds, config.max_seconds) * config.fps))
    t = np.arange(n) * dt
    style = synth_plan.sample_style(rng)
    if style_overrides:
        style = dataclasses.replace(style, **style_overrides)
    segs = synth_plan.sample_plan(rng, n * dt, config.weights(), config)
    psi0 = rng.uniform(-np.pi, np.pi)
    p0 = np.array([rng.uniform(-1, 1), 0.0, rng.uniform(-1, 1)])
    r = _rig()
    for _attempt in range(2):
        ch = synth_plan.build_channels(np.random.default_rng(ss_chan), segs, t, style, config)
        path, psi = _controls(ch, psi0, p0, dt, style)
        feet = synth_body.footsteps(
            ch, path, psi, style, r.rest_balls, dt, np.random.default_rng(ss_gait)
        )
        if feet is not None:
            break
        for s in segs:  # a jump would take off mid-step: keep its crouch, drop the flight
            if s.act == synth_plan.ACT["jump"]:
                s.params = synth_plan.disable_jump(s.params)
    else:  # pragma: no cover - a jump-free plan always has feasible steps
        raise RuntimeError(f"synthetic seed {seed}: no feasible footstep plan")
    loc, pelvis = synth_body.pose_body(
        ch, feet, path, psi, style, r, dt, np.random.default_rng(ss_body)
    )
    aa = rig.matrix_to_axis_angle(loc)  # (N, 22, 3)
    aa[:, 0] = rig.matrix_to_axis_angle(Y_UP_TO_Z_UP @ loc[:, 0])
    poses = np.zeros((n, 156))
    poses[:, :66] = aa.reshape(n, 66)
    return {
        "poses": poses,
        "trans": pelvis @ Y_UP_TO_Z_UP.T,
        "betas": np.zeros(16),
        "dmpls": np.zeros((n, 8)),
        "gender": np.array("male"),
        "mocap_framerate": np.array(float(config.fps)),
        "activity": ch["label"].astype(np.int8),
        "foot_contact": feet["stance"],
    }


# ----------------------------------------------------------------------------- sets on disk

SPLITS = ("train", "test")


def sequence_seed(seed: int, split: str, index: int) -> int:
    """The generate_sequence seed of sequence `index` of a split of the set with `seed`."""
    split_id = SPLITS.index(split)
    return int(np.random.SeedSequence([int(seed), split_id, int(index)]).generate_state(1)[0])


def relpath(split: str, index: int) -> str:
    """Path of a sequence relative to the set root, as listed in the split files."""
    return f"{SUBSET}/{split}/seq_{index:04d}_poses.npz"


def _write_one(job) -> int:
    """Worker: generate and write one sequence; returns its frame count."""
    folder, split, index, seq_seed, config = job
    data = generate_sequence(seq_seed, config)
    fileio.write_npz(Path(folder) / relpath(split, index), data, compressed=True)
    return int(data["poses"].shape[0])


def code_digest() -> str:
    """Digest of the generator's source: a cached set made by other code is made again."""
    h = hashlib.sha256()
    for name in ("synthetic.py", "synth_plan.py", "synth_body.py", "synth_rig.py"):
        h.update((Path(__file__).parent / name).read_bytes())
    return h.hexdigest()[:16]


def _manifest(num_train, num_test, seed, config) -> dict:
    return {
        "generator": "bodiff_jax.data.synthetic",
        "generator_version": GENERATOR_VERSION,
        "code_digest": code_digest(),
        "num_train": int(num_train),
        "num_test": int(num_test),
        "seed": int(seed),
        "config": json.loads(json.dumps(dataclasses.asdict(config))),
        "activities": list(ACTIVITIES),
    }


def read_manifest(root: str | os.PathLike) -> dict | None:
    """The manifest of a complete set at root, or None when there is none (or unreadable)."""
    try:
        return json.loads((Path(root) / MANIFEST).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


def _matches(manifest: dict | None, expected: dict) -> bool:
    return manifest is not None and all(manifest.get(k) == v for k, v in expected.items())


def write_synthetic_set(
    root: str | os.PathLike,
    *,
    num_train: int,
    num_test: int,
    seed: int = 0,
    config: SyntheticConfig | None = None,
    workers: int | None = None,
    progress: bool = False,
) -> Path:
    """Generate a synthetic set and write it at root, atomically -> root.

    Layout: root/SYNTH/{train,test}/seq_XXXX_poses.npz (AMASS .npz layout), the split lists
    root/splits/{train,test}_split.txt (paths relative to root, one a line) and
    root/manifest.json (generator version, counts, seed, config, frames, seconds). Everything
    is written into a temporary sibling folder first and moved into place at the end, so a
    killed run leaves no half-written set (an existing set at root is replaced only then).
    Raises ValueError when root exists and is neither empty nor a set written here.

    workers: processes generating in parallel (None: up to 2 for sets of 16+ sequences).
    """
    config = SyntheticConfig() if config is None else config
    if not isinstance(config, SyntheticConfig):
        raise TypeError(f"config must be a SyntheticConfig, got {type(config).__name__}")
    for name, value in (("num_train", num_train), ("num_test", num_test)):
        if int(value) != value or value < 0:
            raise ValueError(f"{name} = {value}: expected a non-negative integer")
    if num_train + num_test == 0:
        raise ValueError("write_synthetic_set: num_train and num_test are both 0")
    root = Path(root).expanduser()
    if root.exists() and not _replaceable(root):
        raise ValueError(
            f"{root}: exists and is not a synthetic set (no {MANIFEST} from this generator); "
            "refusing to replace it"
        )
    root.parent.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    counts = {"train": int(num_train), "test": int(num_test)}
    tmp = Path(tempfile.mkdtemp(prefix=f".{root.name}.tmp-", dir=root.parent))
    try:
        os.chmod(tmp, fileio.dir_mode())  # mkdtemp makes 0700; the set gets a normal mode
        jobs = []
        for split in SPLITS:
            (tmp / SUBSET / split).mkdir(parents=True)
            jobs += [
                (str(tmp), split, i, sequence_seed(seed, split, i), config)
                for i in range(counts[split])
            ]
        if workers is None:
            workers = min(2, os.cpu_count() or 1) if len(jobs) >= 16 else 1
        if progress:
            print(
                f"bodiff: generating {len(jobs)} synthetic sequences into {root} ...",
                file=sys.stderr,
                flush=True,
            )
        if workers > 1:
            import multiprocessing
            from concurrent.futures import ProcessPoolExecutor

            # spawn: the parent may hold JAX threads, which fork does not survive
            ctx = multiprocessing.get_context("spawn")
            with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
                frames = list(pool.map(_write_one, jobs, chunksize=8))
        else:
            frames = [_write_one(job) for job in jobs]
        (tmp / "splits").mkdir()
        for split in SPLITS:
            lines = "".join(relpath(split, i) + "\n" for i in range(counts[split]))
            (tmp / "splits" / f"{split}_split.txt").write_text(lines, encoding="utf-8")
        manifest = _manifest(num_train, num_test, seed, config)
        manifest["frames"] = {
            "train": int(sum(frames[: counts["train"]])),
            "test": int(sum(frames[counts["train"] :])),
        }
        manifest["seconds"] = round(time.perf_counter() - start, 2)
        manifest["workers"] = int(workers)
        (tmp / MANIFEST).write_text(json.dumps(manifest, indent=1) + "\n", encoding="utf-8")
        fileio.replace_dir(tmp, root)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if progress:
        print(
            f"bodiff: wrote {manifest['frames']['train'] + manifest['frames']['test']} frames "
            f"in {manifest['seconds']:.1f} s",
            file=sys.stderr,
            flush=True,
        )
    return root


def _replaceable(root: Path) -> bool:
    """An empty folder, or one holding a set this generator wrote (any version)."""
    if not root.is_dir():
        return False
    if not any(root.iterdir()):
        return True
    manifest = read_manifest(root)
    return isinstance(manifest, dict) and manifest.get("generator") == "bodiff_jax.data.synthetic"


def default_synthetic_root() -> Path:
    """Where the default set lives: $BODIFF_CACHE (else ~/.cache/bodiff_jax) / synthetic_v1."""
    cache = os.environ.get("BODIFF_CACHE")
    base = Path(cache).expanduser() if cache else Path.home() / ".cache" / "bodiff_jax"
    return base / f"synthetic_v{GENERATOR_VERSION}"


def ensure_default_set(
    num_train: int = DEFAULT_NUM_TRAIN,
    num_test: int = DEFAULT_NUM_TEST,
    *,
    seed: int = 0,
    config: SyntheticConfig | None = None,
    root: str | os.PathLike | None = None,
    workers: int | None = None,
    progress: bool = True,
) -> Path:
    """The default synthetic set -> its root, generated on first use and reused after.

    Reused when root/manifest.json records the same generator version and source digest,
    counts, seed and config; otherwise (absent, stale, different request) it is
    (re)generated atomically. About 130k frames (37 min of motion) for the defaults.
    """
    config = SyntheticConfig() if config is None else config
    root = default_synthetic_root() if root is None else Path(root).expanduser()
    expected = _manifest(num_train, num_test, seed, config)
    if _matches(read_manifest(root), expected):
        return root
    try:
        return write_synthetic_set(
            root,
            num_train=num_train,
            num_test=num_test,
            seed=seed,
            config=config,
            workers=workers,
            progress=progress,
        )
    except OSError:
        # another process may have installed the same set meanwhile
        if _matches(read_manifest(root), expected):
            return root
        raise
