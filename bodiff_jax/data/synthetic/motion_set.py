"""The bundled synthetic motion set: procedural full-body motion in the AMASS file layout.

The project's default data when no AMASS is given (the demo and the tests train on it). A
generator of human-like motion on the 22-joint SMPL skeleton with the default rest offsets
(docs/REFERENCE.md section 2): idle with sway and weight shifts, walking and running at varied speeds with
turns and curved paths, side and backward steps, crouch/squat, reaching to random targets,
waving, looking around, picking up from the floor and jumping, chained by smooth blends, with
per-sequence variation of tempo, amplitude, posture and arm swing. Since generator version 2
also what VR users do standing in a room: turning on the spot (the feet step round), sitting
down on an unseen chair and standing up again, kneeling on one knee, lunges, and hand
gestures among points in front of the chest (while standing, walking, seated or kneeling:
arm motion independent of the gait).

How it stays physical:
* footsteps are planned on the gait phase: a stance foot is pinned where it was put down
  (it cannot slide), a swing foot lands where the pelvis will be over it at mid-stance; the
  pelvis height is the highest the planted legs reach, which gives the gait's bob;
* legs and arms are solved by closed-form two-bone IK: knees and elbows are 1-DOF hinges
  (they bend one way only, within [0, 150 deg]), other joints come from bounded posture
  angles; heels lift where an ankle would over-bend (deep squats, push-off);
* bones are rigid (the pose is local rotations on fixed offsets), the feet stand on z = 0
  (the ground is the foot joints' height at rest), jumps follow ballistic flight;
* lunge and kneel steps are planned on planted feet (one foot swings forward, stays, swings
  back onto the spot it left), the pelvis moves over the front foot; a kneel is planned
  deeper than the rear leg allows and the pelvis is raised until that knee rests on the
  floor (no knee centre below KNEE_FLOOR); sitting lowers the pelvis onto a seat height with
  the trunk leaning forward while the seat does not yet carry the weight.

Motion families: every sequence records ``family`` (its most frequent non-idle activity) and
the per-frame ``activity`` labels; `write_synthetic_set(heldout=...)` keeps one activity out
of the train and test splits entirely and writes a ``heldout`` split made of it.

Cost: about 13 s of CPU time for the default set (280 sequences, 137k frames, 38 min of
motion; 0.094 ms of CPU a frame, generator version 1: 0.087, measured on the same AMD EPYC),
generated in two processes on first use.

Why it is worth learning: the legs follow the walking phase, the path and the stepping
history, which the head and hands show only over time (head bob and sway, arm swing with a
random per-sequence phase offset and gain, arm actions that override the swing), and postures
such as crouching mix knee and hip bending in a per-segment ratio; so the lower body is not a
function of the current frame's trackers.

Files: AMASS SMPL+H layout (docs/REFERENCE.md section 3): ``poses`` (N, 156) float64 axis-angle (root 0:3 in
the Z-up AMASS world, i.e. including the +90 deg X rotation from SMPL's Y-up, body 3:66, hands
zero), ``trans`` (N, 3) the pelvis position in metres (Z-up, the default body model has its
pelvis rest position at the origin), ``betas`` (16,) zeros, ``dmpls`` (N, 8) zeros,
``gender`` "male", ``mocap_framerate`` 60.0; plus ``activity`` (N,) int8 indices into
ACTIVITIES and ``foot_contact`` (N, 2) bool (left, right foot planted), which AMASS readers
ignore, and ``family`` (0-d str). A set is ``root/SYNTH/{train,test}/seq_XXXX_poses.npz`` with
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

from bodiff_jax.io import fileio
from bodiff_jax.geometry import geometry_np as gnp
from bodiff_jax.data.synthetic import body, channels, plan, pose
from bodiff_jax.data.synthetic.plan import ACTIVITIES
from bodiff_jax.geometry.skeleton import SMPL_PARENTS, default_rest_offsets

__all__ = [
    "ACTIVITIES",
    "GENERATOR_VERSION",
    "HELDOUT",
    "HELDOUT_FAMILIES",
    "SyntheticConfig",
    "check_heldout",
    "default_synthetic_root",
    "ensure_default_set",
    "generate_sequence",
    "sequence_family",
    "split_configs",
    "write_synthetic_set",
]

# 2: turning on the spot, sitting down / standing up, kneeling, lunges and VR hand gestures
# (seated and kneeling ones too); a `family` per sequence; held-out-family sets
GENERATOR_VERSION = 2
KNEE_FLOOR = 0.05  # m: lowest height of a knee joint centre (a knee resting on the floor)
SUBSET = "SYNTH"
MANIFEST = "manifest.json"
DEFAULT_NUM_TRAIN, DEFAULT_NUM_TEST = 240, 40

# SMPL (Y up, +Z forward) -> AMASS world (Z up): +90 degrees about X, as real AMASS files hold
Y_UP_TO_Z_UP = gnp.rot_x(np.pi / 2)

DEFAULT_ACTIVITY_WEIGHTS: tuple[tuple[str, float], ...] = (
    ("idle", 1.0), ("walk", 2.5), ("run", 1.0), ("side_step", 0.6), ("backward", 0.6),
    ("crouch", 0.7), ("reach", 0.9), ("wave", 0.6), ("look_around", 0.7), ("pick_up", 0.7),
    ("jump", 0.6), ("turn", 0.7), ("sit_stand", 0.8), ("kneel", 0.6), ("lunge", 0.5),
    ("gesture", 0.8),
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
    first_activity: None, or the activity every sequence starts with (after a calm moment of
      idle for those that start from a quiet stance); the heldout split of a held-out set
      uses it, so that each of its clips shows the family within its first 4 s.
    """

    fps: float = 60.0
    min_seconds: float = 4.0
    max_seconds: float = 12.0
    activity_weights: tuple[tuple[str, float], ...] = DEFAULT_ACTIVITY_WEIGHTS
    walk_speed: tuple[float, float] = (0.6, 1.6)
    run_speed: tuple[float, float] = (2.3, 3.4)
    overlay_prob: float = 0.35
    transition_seconds: tuple[float, float] = (0.3, 0.7)
    first_activity: str | None = None

    def __post_init__(self):
        if not (np.isfinite(self.fps) and 10.0 <= self.fps <= 1000.0):
            raise ValueError(f"SyntheticConfig.fps = {self.fps}: expected 10..1000")
        if not (0.5 <= self.min_seconds <= self.max_seconds <= 600.0):
            raise ValueError(
                f"SyntheticConfig: need 0.5 <= min_seconds ({self.min_seconds}) <= "
                f"max_seconds ({self.max_seconds}) <= 600"
            )
        self.weights()  # validates names and values
        if self.first_activity is not None and self.first_activity not in ACTIVITIES:
            raise ValueError(
                f"SyntheticConfig.first_activity = {self.first_activity!r}: expected one of "
                f"{ACTIVITIES}"
            )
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


_RIG: pose.Rig | None = None


def _rig() -> pose.Rig:
    global _RIG
    if _RIG is None:
        _RIG = pose.Rig(default_rest_offsets(), SMPL_PARENTS)
    return _RIG


def _controls(ch, psi0, p0, dt, style):
    """Derived gait channels and the support path; ch is updated in place."""
    speed = np.hypot(ch["v_fwd"], ch["v_side"])
    g = plan.smoothstep((speed - 1.9) / 0.4)  # 0 walk .. 1 run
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
    fwd, left = body.heading_axes(psi)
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
    style = plan.sample_style(rng)
    if style_overrides:
        style = dataclasses.replace(style, **style_overrides)
    segs = plan.sample_plan(rng, n * dt, config.weights(), config)
    psi0 = rng.uniform(-np.pi, np.pi)
    p0 = np.array([rng.uniform(-1, 1), 0.0, rng.uniform(-1, 1)])
    r = _rig()
    for _attempt in range(3):
        ch = channels.build_channels(np.random.default_rng(ss_chan), segs, t, style, config)
        path, psi = _controls(ch, psi0, p0, dt, style)
        feet = body.footsteps(
            ch, path, psi, style, r.rest_balls, dt, np.random.default_rng(ss_gait)
        )
        if feet is None:
            for s in segs:  # a jump would take off mid-step: keep its crouch, drop the flight
                if s.act == plan.ACT["jump"]:
                    s.params = plan.disable_jump(s.params)
            continue
        if body.apply_foot_events(feet, ch["foot_events"], psi, dt):
            break
        for s in segs:  # a lunge / kneel step with a foot still moving: sink without it
            if "lunge" in s.params:
                s.params = plan.disable_lunge(s.params)
    else:  # pragma: no cover - a plan without jumps and steps always has feasible steps
        raise RuntimeError(f"synthetic seed {seed}: no feasible footstep plan")
    loc, pelvis = _pose_clear_of_floor(ch, feet, path, psi, style, r, dt, ss_body)
    aa = gnp.matrix_to_axis_angle(loc)  # (N, 22, 3)
    aa[:, 0] = gnp.matrix_to_axis_angle(Y_UP_TO_Z_UP @ loc[:, 0])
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
        "family": np.array(sequence_family(ch["label"])),
    }


def sequence_family(labels: np.ndarray) -> str:
    """The motion family of a sequence: its most frequent activity other than idle (idle
    when there is nothing else). Held-out sets exclude a family from every frame of the
    training split, not only from the sequences it names (see `write_synthetic_set`)."""
    counts = np.bincount(np.asarray(labels, np.int64), minlength=len(ACTIVITIES))
    counts[ACTIVITIES.index("idle")] = 0
    return ACTIVITIES[int(counts.argmax())] if counts.any() else "idle"


def _pose_clear_of_floor(ch, feet, path, psi, style, r, dt, ss_body, passes: int = 4):
    """pose_body, with the pelvis raised where a knee would sink below KNEE_FLOOR (a kneel is
    planned deeper than the rear leg allows: the knee comes to rest on the floor)."""
    n = path.shape[0]
    ch["h_lift"] = np.zeros(n)
    radius = max(2, round(0.1 / dt))
    for _ in range(passes):
        loc, pelvis = pose.pose_body(
            ch, feet, path, psi, style, r, dt, np.random.default_rng(ss_body)
        )
        if not ch["drop"].max() > 0.3:  # only deep poses bring a knee near the floor
            break
        _, pos = gnp.forward_kinematics(loc, r.offsets, pelvis, r.parents)
        deficit = np.maximum(KNEE_FLOOR - pos[:, [4, 5], 1].min(1), 0.0)  # (N,) metres
        if deficit.max() < 1e-4:
            break
        ch["h_lift"] += body.upper_envelope(1.1 * deficit, radius)
    return loc, pelvis


# ----------------------------------------------------------------------------- sets on disk

SPLITS = ("train", "test")
HELDOUT = "heldout"  # the split of a held-out family
# families that can be held out: activities that occur only as whole segments of a plan (the
# upper-body ones - reach, wave, gesture, look_around - also ride on other segments as
# overlays, and idle / walk / turn also occur inside other segments, so none of those could
# be kept out of training)
HELDOUT_FAMILIES = (
    "sit_stand", "kneel", "lunge", "jump", "pick_up", "crouch", "run", "side_step", "backward",
)  # fmt: skip


def sequence_seed(seed: int, split: str, index: int) -> int:
    """The generate_sequence seed of sequence `index` of a split of the set with `seed`."""
    split_id = (*SPLITS, HELDOUT).index(split)
    return int(np.random.SeedSequence([int(seed), split_id, int(index)]).generate_state(1)[0])


def relpath(split: str, index: int) -> str:
    """Path of a sequence relative to the set root, as listed in the split files."""
    return f"{SUBSET}/{split}/seq_{index:04d}_poses.npz"


def _write_one(job) -> tuple[int, str, list[int]]:
    """Worker: generate and write one sequence -> (frames, family, frames per activity)."""
    folder, split, index, seq_seed, config = job
    data = generate_sequence(seq_seed, config)
    fileio.write_npz(Path(folder) / relpath(split, index), data, compressed=True)
    counts = np.bincount(data["activity"].astype(np.int64), minlength=len(ACTIVITIES))
    return int(data["poses"].shape[0]), str(data["family"]), counts.tolist()


def check_heldout(family: str | None) -> str | None:
    """A valid held-out family name (or None) -> itself; ValueError naming the choices."""
    if family is not None and family not in HELDOUT_FAMILIES:
        raise ValueError(
            f"heldout family {family!r}: expected one of {HELDOUT_FAMILIES} (activities that "
            "occur only as whole segments, so they can be kept out of training entirely)"
        )
    return family


def split_configs(config: SyntheticConfig, heldout: str | None) -> dict[str, SyntheticConfig]:
    """Split -> generator config. With a held-out family: train and test never draw it; the
    heldout split draws it with half of the total weight (so it alternates with the other
    activities in their usual mix, and every transition into and out of it is there)."""
    if heldout is None:
        return {split: config for split in SPLITS}
    check_heldout(heldout)
    others = tuple((n, w) for n, w in config.activity_weights if n != heldout and w > 0)
    if not others:
        raise ValueError(f"heldout {heldout!r}: no other activity has a weight")
    without = dataclasses.replace(config, activity_weights=others)
    total = sum(w for _, w in others)
    with_it = dataclasses.replace(
        config, activity_weights=((heldout, total), *others), first_activity=heldout
    )
    return {"train": without, "test": without, HELDOUT: with_it}


def code_digest() -> str:
    """Digest of the generator's source: a cached set made by other code is made again."""
    h = hashlib.sha256()
    here = Path(__file__).parent
    for name in ("motion_set.py", "plan.py", "channels.py", "body.py",
                 "pose.py", "rig.py", "../../geometry/geometry_np.py"):
        h.update((here / name).read_bytes())
    return h.hexdigest()[:16]


def _manifest(num_train, num_test, seed, config, heldout=None, num_heldout=0) -> dict:
    out = {
        "generator": "bodiff_jax.data.synthetic",
        "generator_version": GENERATOR_VERSION,
        "code_digest": code_digest(),
        "num_train": int(num_train),
        "num_test": int(num_test),
        "seed": int(seed),
        "config": json.loads(json.dumps(dataclasses.asdict(config))),
        "activities": list(ACTIVITIES),
        "heldout": heldout,
    }
    if heldout is not None:
        out["num_heldout"] = int(num_heldout)
    return out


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
    heldout: str | None = None,
    num_heldout: int | None = None,
) -> Path:
    """Generate a synthetic set and write it at root, atomically -> root.

    Layout: root/SYNTH/{train,test}/seq_XXXX_poses.npz (AMASS .npz layout), the split lists
    root/splits/{train,test}_split.txt (paths relative to root, one a line) and
    root/manifest.json (generator version, counts, seed, config, frames, seconds). Everything
    is written into a temporary sibling folder first and moved into place at the end, so a
    killed run leaves no half-written set (an existing set at root is replaced only then).
    Raises ValueError when root exists and is neither empty nor a set written here.

    workers: processes generating in parallel (None: up to 2 for sets of 16+ sequences).
    heldout: a family of HELDOUT_FAMILIES kept out of the train and test splits entirely (no
      frame of them has it) and written as a third split, ``heldout`` (num_heldout
      sequences, default num_test; list ``splits/heldout_split.txt``), generated like the
      others but with that activity in every sequence. The manifest records each sequence's
      family and the frames per activity of each split.
    """
    config = SyntheticConfig() if config is None else config
    if not isinstance(config, SyntheticConfig):
        raise TypeError(f"config must be a SyntheticConfig, got {type(config).__name__}")
    for name, value in (("num_train", num_train), ("num_test", num_test)):
        if int(value) != value or value < 0:
            raise ValueError(f"{name} = {value}: expected a non-negative integer")
    if num_train + num_test == 0:
        raise ValueError("write_synthetic_set: num_train and num_test are both 0")
    check_heldout(heldout)
    num_heldout = 0 if heldout is None else int(num_test if num_heldout is None else num_heldout)
    if num_heldout < 0:
        raise ValueError(f"num_heldout = {num_heldout}: expected a non-negative integer")
    configs = split_configs(config, heldout)
    splits = SPLITS if heldout is None else (*SPLITS, HELDOUT)
    root = Path(root).expanduser()
    if root.exists() and not _replaceable(root):
        raise ValueError(
            f"{root}: exists and is not a synthetic set (no {MANIFEST} from this generator); "
            "refusing to replace it"
        )
    root.parent.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    counts = {"train": int(num_train), "test": int(num_test), HELDOUT: num_heldout}
    tmp = Path(tempfile.mkdtemp(prefix=f".{root.name}.tmp-", dir=root.parent))
    try:
        os.chmod(tmp, fileio.dir_mode())  # mkdtemp makes 0700; the set gets a normal mode
        jobs = []
        for split in splits:
            (tmp / SUBSET / split).mkdir(parents=True)
            jobs += [
                (str(tmp), split, i, sequence_seed(seed, split, i), configs[split])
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
                results = list(pool.map(_write_one, jobs, chunksize=8))
        else:
            results = [_write_one(job) for job in jobs]
        (tmp / "splits").mkdir()
        for split in splits:
            lines = "".join(relpath(split, i) + "\n" for i in range(counts[split]))
            (tmp / "splits" / f"{split}_split.txt").write_text(lines, encoding="utf-8")
        manifest = _manifest(num_train, num_test, seed, config, heldout, num_heldout)
        manifest["frames"], manifest["families"], manifest["activity_frames"] = {}, {}, {}
        first = 0
        for split in splits:
            part = results[first : first + counts[split]]
            first += counts[split]
            manifest["frames"][split] = int(sum(r[0] for r in part))
            manifest["families"][split] = [r[1] for r in part]
            per_act = np.sum([r[2] for r in part], axis=0) if part else np.zeros(len(ACTIVITIES))
            manifest["activity_frames"][split] = {
                name: int(c) for name, c in zip(ACTIVITIES, per_act) if c
            }
        if heldout is not None:
            leaked = manifest["activity_frames"]["train"].get(heldout, 0)
            if leaked:  # pragma: no cover - split_configs gives it zero weight
                raise RuntimeError(f"heldout {heldout!r}: {leaked} training frames have it")
        manifest["seconds"] = round(time.perf_counter() - start, 2)
        manifest["workers"] = int(workers)
        (tmp / MANIFEST).write_text(json.dumps(manifest, indent=1) + "\n", encoding="utf-8")
        fileio.replace_dir(tmp, root)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if progress:
        print(
            f"bodiff: wrote {sum(manifest['frames'].values())} frames "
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


def default_synthetic_root(heldout: str | None = None) -> Path:
    """Where the default set lives: $BODIFF_CACHE (else ~/.cache/bodiff_jax) /
    synthetic_v<GENERATOR_VERSION> (with a held-out family: ..._heldout_<family>)."""
    cache = os.environ.get("BODIFF_CACHE")
    base = Path(cache).expanduser() if cache else Path.home() / ".cache" / "bodiff_jax"
    name = f"synthetic_v{GENERATOR_VERSION}"
    return base / (name if heldout is None else f"{name}_heldout_{check_heldout(heldout)}")


def ensure_default_set(
    num_train: int = DEFAULT_NUM_TRAIN,
    num_test: int = DEFAULT_NUM_TEST,
    *,
    seed: int = 0,
    config: SyntheticConfig | None = None,
    root: str | os.PathLike | None = None,
    workers: int | None = None,
    progress: bool = True,
    heldout: str | None = None,
    num_heldout: int | None = None,
) -> Path:
    """The default synthetic set -> its root, generated on first use and reused after.

    Reused when root/manifest.json records the same generator version and source digest,
    counts, seed, config and held-out family; otherwise (absent, stale, different request)
    it is (re)generated atomically. About 130k frames (37 min of motion) for the defaults.
    heldout / num_heldout: see `write_synthetic_set` (default root: ..._heldout_<family>).
    """
    config = SyntheticConfig() if config is None else config
    root = default_synthetic_root(heldout) if root is None else Path(root).expanduser()
    check_heldout(heldout)
    num_heldout = 0 if heldout is None else int(num_test if num_heldout is None else num_heldout)
    expected = _manifest(num_train, num_test, seed, config, heldout, num_heldout)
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
            heldout=heldout,
            num_heldout=num_heldout,
        )
    except OSError:
        # another process may have installed the same set meanwhile
        if _matches(read_manifest(root), expected):
            return root
        raise
