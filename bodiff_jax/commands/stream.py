"""`bodiff stream`: online full-body poses from VR tracker frames (HMD + two controllers).

    bodiff stream --random-tiny --synthetic                        # demo: no headset, no weights
    bodiff stream --checkpoint runs/tiny < frames.jsonl            # JSON lines on stdin
    bodiff stream --checkpoint runs/tiny --udp 127.0.0.1:9000      # one JSON per datagram
    bodiff stream --checkpoint runs/tiny --input session.csv --realtime --gif session.gif
    bodiff stream --checkpoint runs/tiny --convention unity --calibrate 1.0 --out poses.jsonl
    bodiff stream --checkpoint model.pt --mode fast --udp 127.0.0.1:9000 --osc 127.0.0.1:9001

Tracker records (layouts: `bodiff_jax.vr.records`) in the device convention `--convention`
(`bodiff_jax.vr.conventions`) come from stdin, loopback UDP, a recorded file or a synthetic
motion (`bodiff_jax.vr.sources`, `.synthetic`), are resampled to `--fps` with dropped devices
interpolated / held / flagged lost (`.resample`), and go through `.pipeline.StreamPipeline`
(adapter -> 54-D signal -> Streamer -> FK); one pose record a frame goes to stdout or --out as
JSON lines or npy-stream (`.sinks`, which documents both), with --osc as OSC messages over
UDP and with --lsl as LSL samples, one a frame (layout: docs/STREAM_OUTPUT.md and
`bodiff_jax.vr.sinks`). --checkpoint takes a training workdir, a step folder, or official
weights (.pt / .npz). --out is written as the stream goes (flushed per record: it can be
followed live, and an interrupted run leaves the complete records so far), not atomically. Bad input is reported on stderr and skipped; stderr also gets
a running latency line every --latency-every frames and a summary at the end.

No input record can stop the stream: a timestamp that is no clock (NaN, 1e308) or that jumps
from the stream's clock without the next records following it is skipped (`vr.resample.
TimestampGuard`), device values out of range are missing, and --idle-timeout ends a live input
(UDP, stdin, --input) that sent nothing usable for that long. When frames come faster than the
model runs, --overload skip (the UDP default) gives poses to the frames of the newest
--max-backlog records waiting and drops the older ones; dropped frames and input records lost (timestamp gaps, kernel drops) are counted in
the progress line, the summary and each record (docs/STREAM_OUTPUT.md). --udp listens on
loopback only unless --allow-remote (then any host can inject poses; the log says so).

This module is the argument parsing and the wiring; the parts live in `bodiff_jax.vr`.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import math
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from bodiff_jax.inference import tracker_fit
from bodiff_jax import vr
from bodiff_jax.commands import _common as C
from bodiff_jax.errors import UserError
from bodiff_jax.vr import records, sinks, sources
from bodiff_jax.vr.latency import LatencyMeter
from bodiff_jax.vr.pipeline import (
    StreamPipeline,
    StreamStats,
    stream_batches,
    warm_up,
)
from bodiff_jax.vr.session import FORMATS
from bodiff_jax.vr.sources import UdpSource
from bodiff_jax.vr.synthetic import synthetic_session_lines

__all__ = ["main"]


def _log(msg: str) -> None:
    print(f"bodiff stream: {msg}", file=sys.stderr, flush=True)


def _floats3(text: str) -> tuple[float, float, float]:
    parts = [p for p in text.replace(",", " ").split() if p]
    try:
        vals = tuple(float(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected x,y,z numbers, got {text!r}") from None
    if len(vals) != 3:
        raise argparse.ArgumentTypeError(f"expected 3 numbers x,y,z, got {text!r}")
    return vals  # type: ignore[return-value]


def _parser() -> argparse.ArgumentParser:
    first, examples, notes = C.split_doc(__doc__)
    notes += ("\n\nRecord layouts: bodiff_jax/vr/records.py; conventions and calibration: "
              "bodiff_jax/vr/conventions.py, calibration.py; output formats: "
              "bodiff_jax/vr/sinks.py, docs/STREAM_OUTPUT.md.")
    p = C.make_parser("bodiff stream", first, examples, notes=notes, parents=(
        C.checkpoint_options(required=False, title="model (--checkpoint or --random-tiny)"),
        C.sampling_options(stride=False), C.gif_options(frames=900)))
    m = p.add_argument_group("streaming")
    m.add_argument("--random-tiny", action="store_true",
                   help="a tiny DiT with random weights (demo and tests; poses are noise)")
    m.add_argument("--mode", choices=("paper", "fast", "fast-bf16"), default=None,
                   help="a Streamer preset (inference.streamer.STREAMER_MODES); it sets --steps, "
                        "--warm-start, --warm-start-frac and --compute-dtype. fast: one network "
                        "call a frame (60 fps for the official model on 2 CPU cores)")
    m.add_argument("--compute-dtype", default="float32", choices=("float32", "bfloat16"),
                   help="GEMM operand dtype (bfloat16: faster, ~0.1 degree from float32)")
    m.add_argument("--eta", type=float, default=0.0, help="DDIM eta")
    m.add_argument("--warm-start", action="store_true",
                   help="fast mode: start each window from the previous one, noised part-way")
    m.add_argument("--warm-start-frac", type=float, default=0.3,
                   help="fraction of the reverse steps a warm start runs")
    m.add_argument("--no-warmup", action="store_true",
                   help="do not compile before the first frame (the first pose is then slow)")

    i = p.add_argument_group("input")
    isrc = i.add_mutually_exclusive_group()
    isrc.add_argument("--input", metavar="FILE", help="replay a recorded session (.jsonl/.csv)")
    isrc.add_argument("--udp", metavar="HOST:PORT", help="listen for JSON datagrams")
    isrc.add_argument("--synthetic", action="store_true",
                      help="a synthetic motion rendered into --convention as input (with "
                      "--calibrate: after that long of the calibration pose)")
    i.add_argument("--synthetic-seed", type=int, default=0, metavar="N",
                   help="seed of the --synthetic motion")
    i.add_argument("--synthetic-seconds", type=float, default=4.0,
                   help="length of the --synthetic motion")
    i.add_argument("--realtime", action="store_true",
                   help="replay --input/--synthetic at its own speed (default: fast as possible)")
    i.add_argument("--allow-remote", action="store_true",
                   help="listen (--udp) on / send (--osc) to a non-loopback address. This "
                   "exposes the stream: any host that can reach the --udp port can inject "
                   "tracker poses (there is no authentication), and --osc sends the user's "
                   "motion over the network. Default: loopback only")
    i.add_argument("--idle-timeout", type=float, default=None,
                   help="stop after this many seconds without a usable record (UDP, stdin, "
                   "--input): malformed input does not keep the stream alive")
    i.add_argument("--overload", choices=("skip", "queue"), default=None,
                   help="when records come faster than the model: skip (of the records "
                   "waiting, the frames of the newest --max-backlog get poses, older ones are "
                   "dropped and counted: latency stays within about that many model calls) or "
                   "queue (every frame, latency grows); default skip for --udp, queue for "
                   "stdin, --input and --synthetic")
    i.add_argument("--max-backlog", type=int, default=3, metavar="N",
                   help="--overload skip: records waiting at once whose frames still get "
                   "poses (a stall shorter than N records loses none)")
    i.add_argument("--input-format", default="auto", choices=FORMATS, help="record format")
    i.add_argument("--convention", default="openxr", choices=vr.CONVENTIONS,
                   help="device axes and quaternion conventions")
    C.add_up_option(i, "generic convention: the devices' up axis", auto=False)
    i.add_argument("--forward", choices=C.UP_AXES[1:], metavar="AXIS",
                   help="generic convention: the devices' forward axis: x, y, z, -x, -y, -z")
    i.add_argument("--quat-order", choices=vr.QUAT_ORDERS,
                   help="order of quaternion lists (default: xyzw for openxr/unity, else wxyz)")
    i.add_argument("--time-unit", default="s", choices=tuple(records.TIME_UNITS),
                   help="unit of the records' 't' field")
    i.add_argument("--input-fps", type=float, default=60.0,
                   help="frame rate of records without a 't' field")
    i.add_argument("--fps", type=float, default=60.0, help="model frame rate (training: 60)")
    i.add_argument("--max-gap", type=float, default=0.5,
                   help="seconds a dropped device is interpolated/held before 'lost'")
    i.add_argument("--lookahead", type=float, default=None,
                   help="seconds to wait for late samples (interpolates dropouts; adds latency); "
                   "default 0 live, --max-gap for files")

    c = p.add_argument_group("calibration and device offsets")
    c.add_argument("--calibrate", type=float, default=0.0, metavar="SECONDS",
                   help="estimate scale, yaw and device rotation offsets from the first SECONDS "
                   "of a user standing still (see --calibration-pose)")
    c.add_argument("--calibration-pose", default="T", choices=("T", "A"),
                   help="the pose held while calibrating")
    c.add_argument("--scale-from", default="head", choices=("head", "span"),
                   help="calibrated scale from the head height (floor known) or the wrist span")
    c.add_argument("--calibration", metavar="FILE", help="a calibration JSON to apply")
    c.add_argument("--save-calibration", metavar="FILE", help="write the calibration JSON")
    c.add_argument("--scale", type=float, help="height scale (default height / user height)")
    c.add_argument("--height", type=float, help="user stature in metres (sets the scale)")
    c.add_argument("--yaw-deg", type=float, help="heading correction about the up axis")
    c.add_argument("--floor", type=float, help="floor height along the input's up axis")
    c.add_argument("--hmd-offset", type=_floats3, metavar="X,Y,Z",
                   help="head joint in the HMD frame (OpenXR axes, m; default 0,-0.06,0.08)")
    c.add_argument("--left-offset", type=_floats3, metavar="X,Y,Z",
                   help="left wrist in the left grip frame (default 0,0.07,0)")
    c.add_argument("--right-offset", type=_floats3, metavar="X,Y,Z",
                   help="right wrist in the right grip frame (default 0,0.07,0)")

    o = p.add_argument_group("output")
    o.add_argument("--out", metavar="FILE", help="write records here (default stdout)")
    o.add_argument("--format", default="jsonl", choices=("jsonl", "npy-stream"),
                   help="record format of --out / stdout")
    o.add_argument("--rotations", default="6d", choices=sinks.ROTATIONS,
                   help="rotation layout of the records (and of --osc)")
    o.add_argument("--positions-frame", default="training", choices=sinks.POSITION_FRAMES,
                   help="joint positions in the training world or the device's")
    o.add_argument("--digits", type=int, default=6, help="jsonl: decimals kept")
    o.add_argument("--osc", metavar="HOST:PORT", default=None,
                   help="also send one OSC message a frame over UDP (python-osc; layout in "
                        "docs/STREAM_OUTPUT.md); loopback unless --allow-remote")
    o.add_argument("--osc-address", default=sinks.OSC_ADDRESS, metavar="PATH",
                   help="OSC address of the pose messages")
    o.add_argument("--lsl", metavar="NAME", default=None,
                   help="also push one LSL sample a frame to an outlet NAME (pylsl; type Mocap, "
                        "the OSC layout as float32 channels; announced on the local network)")
    o.add_argument("--max-frames", type=int, help="stop after this many poses")
    o.add_argument("--latency-every", type=int, default=60,
                   help="print the running latency every N frames (0: only the summary)")
    o.add_argument("--quiet", action="store_true", help="no messages but errors and the summary")
    return p


def build_adapter(args) -> vr.DeviceAdapter:
    """The DeviceAdapter of the parsed options (convention, axes, offsets, calibration)."""
    conv = vr.convention(args.convention, up=args.up, forward=args.forward,
                         quat_order=args.quat_order)
    d2j = vr.DeviceToJoint().replace_offsets(head=args.hmd_offset, left=args.left_offset,
                                             right=args.right_offset)
    cal = vr.Calibration.load(args.calibration) if args.calibration else vr.Calibration()
    if args.scale is not None and args.height is not None:
        raise UserError("give --scale or --height, not both")
    changes: dict[str, Any] = {}
    if args.scale is not None:
        changes["scale"] = args.scale
    if args.height is not None:
        changes["scale"] = vr.scale_for_height(args.height)
    if args.yaw_deg is not None:
        changes["yaw"] = math.radians(args.yaw_deg)
    if args.floor is not None:
        changes["floor"] = args.floor
    return vr.DeviceAdapter(conv, device_to_joint=d2j,
                            calibration=dataclasses.replace(cal, **changes))


def load_model(args):
    """(params, model_config, diffusion_config, description) from --checkpoint/--random-tiny."""
    import jax

    from bodiff_jax.diffusion.schedule import DiffusionConfig

    if args.random_tiny:
        from bodiff_jax import models
        from bodiff_jax.models import DiTConfig

        cfg = DiTConfig.tiny()
        params = models.init_params(jax.random.key(args.seed), cfg)
        return params, cfg, DiffusionConfig(), f"random tiny DiT (seed {args.seed})"
    model = C.resolve_model(args.checkpoint, use_ema=not args.no_ema, say=_log)
    from bodiff_jax.models import DiTConfig

    if not isinstance(model.config.model, DiTConfig):
        raise UserError(f"--checkpoint {args.checkpoint}: stream needs a BoDiffusion DiT, "
                        f"this is {type(model.config.model).__name__}")
    which = "" if model.kind == "official" else (
        " (params)" if args.no_ema else " (EMA params)")
    return model.params, model.config.model, model.config.diffusion, model.describe() + which


def make_streamer(args, params, model_config, diffusion_config):
    """The Streamer of the parsed options (random tiny weights or --checkpoint), with
    the tracker fit when on."""
    import jax

    from bodiff_jax.inference.streamer import Streamer

    return Streamer(params, model_config, steps=args.steps, sampler=args.sampler, eta=args.eta,
                    warm_start=args.warm_start, warm_start_frac=args.warm_start_frac,
                    compute_dtype=args.compute_dtype, key=jax.random.key(args.seed),
                    diffusion_config=diffusion_config)  # fmt: skip


def apply_mode(args) -> None:
    """--mode: replace the step settings by the preset's (inference.streamer.STREAMER_MODES)."""
    if args.mode is None:
        return
    from bodiff_jax.inference.streamer import STREAMER_MODES

    preset = STREAMER_MODES[args.mode]
    args.steps = preset["steps"]
    args.warm_start = preset["warm_start"]
    args.warm_start_frac = preset.get("warm_start_frac", args.warm_start_frac)
    args.compute_dtype = preset["compute_dtype"]


def main(argv: list[str] | None = None) -> int:
    """`bodiff stream`: exit status 0, or 2 with one line on stderr for a user error."""
    from bodiff_jax.commands import _common

    return _common.run_command("bodiff stream", _main, argv)


def _main(argv: list[str] | None = None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    if (args.checkpoint is None) == (not args.random_tiny):
        parser.error("give one of --checkpoint PATH or --random-tiny")
    apply_mode(args)
    if args.steps < 1:
        parser.error(f"--steps must be >= 1, got {args.steps}")
    if args.convention == "generic" and (args.up is None or args.forward is None):
        parser.error("--convention generic needs --up and --forward (e.g. --up z --forward x)")
    if args.realtime and not (args.input or args.synthetic):
        parser.error("--realtime applies to --input or --synthetic")
    C.positive("--gif-frames", args.gif_frames)
    C.positive("--max-frames", args.max_frames)
    C.positive("--max-backlog", args.max_backlog)
    C.check_animation_path(args.gif)
    C.check_writable(args.out, "--out")
    C.check_writable(args.save_calibration, "--save-calibration")
    say: Callable[[str], None] = (lambda m: None) if args.quiet else _log
    if args.input and not os.path.isfile(args.input):
        raise UserError(f"--input {args.input}: no such file")
    if args.calibration and not os.path.isfile(args.calibration):
        raise UserError(f"--calibration {args.calibration}: no such file")
    if args.idle_timeout is not None and not (math.isfinite(args.idle_timeout)
                                              and args.idle_timeout > 0):
        parser.error(f"--idle-timeout must be a positive number of seconds, got "
                     f"{args.idle_timeout}")
    args.idle = sources.IdleClock(args.idle_timeout)
    osc = None
    try:
        adapter = build_adapter(args)
        if args.osc:
            osc = sinks.OscSender(args.osc, address=args.osc_address,
                                  allow_remote=args.allow_remote)
        lsl = (sinks.LslSender(args.lsl, rotations=args.rotations, fps=args.fps)
               if args.lsl else None)
        udp = (UdpSource(args.udp, allow_remote=args.allow_remote, idle=args.idle,
                         on_message=say) if args.udp else None)
    except UserError:
        raise
    except (ValueError, OSError) as err:
        raise UserError(str(err)) from err
    args.osc_sender = osc
    args.lsl_sender = lsl

    params, model_config, diffusion_config, desc = load_model(args)
    streamer = make_streamer(args, params, model_config, diffusion_config)
    fit = args.fit_trackers == "on" or (  # auto: a training checkpoint (not official weights)
        args.fit_trackers == "auto" and args.checkpoint is not None
        and not Path(args.checkpoint).is_file())
    if fit:  # wrists on the controllers, head and wrists at the tracked orientations
        streamer = tracker_fit.FittedStreamer(streamer)
    say(f"model: {desc}; sampler {args.sampler}, steps {args.steps}"
        + (f", warm start {args.warm_start_frac:g}" if args.warm_start else "")
        + (f", {args.compute_dtype}" if args.compute_dtype != "float32" else "")
        + (f" (mode {args.mode})" if args.mode else "")
        + ("; tracker fit on" if fit else ""))
    if not args.no_warmup:
        say(f"compiled in {warm_up(streamer, 2 if args.warm_start else 1):.1f} s")

    with contextlib.ExitStack() as stack:
        if udp is not None:
            stack.callback(udp.close)
        if osc is not None:
            stack.callback(osc.close)
            say(f"sending OSC {args.osc_address} to {osc.host}:{osc.port}")
        if lsl is not None:
            stack.callback(lsl.close)
            say(f"LSL outlet {lsl.name!r}: {lsl.channels} float32 channels at {args.fps:g} Hz")
        return _run(args, adapter, streamer, udp, records.Messages(say), say, stack)


def _open_lines(args, adapter, udp, say, stack):
    """(lines as (text, where), format, pending) of the chosen input; pending: a callable
    (is more input waiting now?) for live inputs, else None."""
    fmt = args.input_format
    if args.input:
        fh = stack.enter_context(open(args.input, newline=""))  # noqa: SIM115
        if fmt == "auto" and args.input.lower().endswith(".csv"):
            fmt = "csv"
        lines = records.numbered_lines(fh, args.input)
        if args.idle_timeout is None:
            return lines, fmt, None
        threaded = sources.ThreadedLines(lines, idle=args.idle, on_message=say)
        return threaded, fmt, threaded.pending
    if args.synthetic:
        lines = synthetic_session_lines(
            adapter, seed=args.synthetic_seed, seconds=args.synthetic_seconds,
            calibration_seconds=args.calibrate, calibration_pose=args.calibration_pose)
        return ((ln, f"synthetic:{n + 1}") for n, ln in enumerate(lines)), "jsonl", None
    if udp is not None:
        host, port = udp.address[0], udp.address[1]
        if udp.remote:
            say(f"listening on udp {host}:{port} (--allow-remote: NOT loopback only; any host "
                "that can reach this port can inject tracker poses and so drive the avatar; "
                "there is no authentication)")
        else:
            say(f"listening on udp {host}:{port} (loopback only: other machines cannot send; "
                "--allow-remote to accept them)")
        return iter(udp), "jsonl", udp.pending
    threaded = sources.ThreadedLines(records.numbered_lines(sys.stdin, "stdin"), idle=args.idle,
                                     on_message=say)
    return threaded, fmt, threaded.pending


def _open_writer(args, adapter, conv, stack):
    """The record writer on --out (flushed per record, see the module docstring) or stdout."""
    binary = args.format == "npy-stream"
    if args.out:
        out = stack.enter_context(open(args.out, "wb" if binary else "w"))  # noqa: SIM115
    else:
        out = sys.stdout.buffer if binary else sys.stdout
    if not binary:
        return sinks.JsonlWriter(out, conv, digits=args.digits)
    return sinks.NpyStreamWriter(out, conv, meta={
        "fps": args.fps, "convention": adapter.convention.to_dict(),
        "positions_frame": args.positions_frame})


def _resampler_kind(msg: str) -> str:
    """The message kind (counted in the summary) of a Resampler message."""
    if "out of order" in msg:
        return "out-of-order timestamps"
    if "dropped" in msg and "timestamp" in msg:
        return "implausible timestamps"
    return "tracking changes"


def _run(args, adapter, streamer, udp, messages, say, stack) -> int:
    offline = bool(args.input) or args.synthetic
    lookahead = args.lookahead if args.lookahead is not None else (args.max_gap if offline else 0.0)
    rparser = records.RecordParser(quat_order=adapter.convention.quat_order, messages=messages,
                                   time_unit=args.time_unit, input_fps=args.input_fps)
    resampler = vr.Resampler(fps=args.fps, lookahead=lookahead, max_gap=args.max_gap,
                             normal_gap=min(0.05, args.max_gap),
                             on_message=lambda m: messages(m, _resampler_kind(m)))
    lines, fmt, pending = _open_lines(args, adapter, udp, say, stack)

    def saved(cal, report):
        if args.save_calibration:
            cal.save(args.save_calibration, report=report)
            say(f"calibration saved to {args.save_calibration}")

    pipeline = StreamPipeline(streamer, adapter, calibrate_seconds=args.calibrate,
                              calibration_pose=args.calibration_pose, scale_from=args.scale_from,
                              on_message=say, on_calibrated=saved)
    conv = sinks.RecordConverter(args.rotations, args.positions_frame, lambda: pipeline.adapter)
    writer = _open_writer(args, adapter, conv, stack)
    stack.callback(writer.close)
    meter = LatencyMeter()
    gif_positions: list[np.ndarray] = []
    counts = sources.InputCounts()
    stats = StreamStats(input=counts)
    policy = args.overload or ("skip" if udp is not None else "queue")
    if udp is not None or args.overload:
        say(f"overload policy: {policy} (" + (
            f"of the records waiting while the model is busy, the newest {args.max_backlog} "
            "make poses, older ones' frames are dropped"
            if policy == "skip" else "every frame gets a pose; latency grows under overload")
            + ")")
    count = 0
    try:
        batches = sources.device_frame_batches(
            lines, rparser, resampler, fmt=fmt, pending=pending, idle=args.idle, counts=counts,
            kernel_dropped=(lambda: udp.kernel_dropped) if udp is not None else None)
        for rec in stream_batches(pipeline, batches, policy=policy, keep=args.max_backlog,
                                  max_records=args.max_frames,
                                  pacer=sources.RealtimePacer() if args.realtime else None,
                                  stats=stats, on_message=lambda m: messages(m, "overload")):
            writer.write(rec)
            if args.osc_sender is not None:
                args.osc_sender.send(rec, conv)
            if args.lsl_sender is not None:
                args.lsl_sender.send(rec, conv)
            meter.add(model=rec.compute_ms, pipeline=rec.pipeline_ms)
            count += 1
            if args.gif:
                gif_positions.append(conv.positions(rec))
            if not args.quiet and args.latency_every and count % args.latency_every == 0:
                _log(f"{meter.line(rec.frame)}; {stats.line()}")
    except KeyboardInterrupt:
        _log("interrupted")
    except BrokenPipeError:
        return 0
    except UserError:
        raise
    except ValueError as err:  # a bad CSV header and the like
        raise UserError(str(err)) from err
    writer.close()

    lat = ", ".join(f"{k} mean {v['mean_ms']:.1f} ms, p95 {v['p95_ms']:.1f} ms"
                    for k, v in meter.summary().items()) or "no frames"
    kernel = ("" if counts.kernel_dropped is None
              else f", {counts.kernel_dropped} datagrams dropped by the kernel")
    if pipeline.nonfinite:
        kernel += f", {pipeline.nonfinite} frames without a pose (non-finite model input)"
    _log(f"{count} poses; {lat}; {stats.dropped} frames dropped (overload, policy {policy}), "
         f"{counts.missing} input records missing (timestamp gaps){kernel}; "
         f"input: {messages.summary()}")
    if args.gif and gif_positions:
        from bodiff_jax.io.viz import animate_skeletons

        path = animate_skeletons([np.stack(gif_positions)], ["streamed"], args.gif,
                                 fps=25.0, source_fps=args.fps,
                                 max_frames=args.gif_frames)
        say(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
