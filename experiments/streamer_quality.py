"""The online Streamer's accuracy and smoothness against offline sampling, on a test split.

    python -m experiments.streamer_quality --checkpoint runs/demo/bodiffusion
    python -m experiments.streamer_quality --checkpoint CKPT --modes fast paper --sequences 20

Streams each test clip frame by frame through `inference.Streamer` in each preset (causal:
every pose from the frames up to it), evaluates the poses like `bodiff evaluate` does (raw:
no filter, no tracker fit; MPJPE, MPJRE, jitter and the ground truth's jitter), and, for
reference, the same model sampled offline (windows over the whole clip, the checkpoint's
fusion, 50 steps). Writes runs/streamer_quality/{table.md,results.json} and prints the table
with the machine.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax
import numpy as np

from bodiff_jax.evaluation import evaluate as E
from bodiff_jax.io import fileio
from bodiff_jax import machine, runs
from bodiff_jax.inference.streamer import STREAMER_MODES, Streamer

COLUMNS = ("mpjpe_cm", "mpjre_deg", "jitter_km_s3", "gt_jitter_km_s3", "hand_pe_cm")


def streamer_predictor(params, config, mode: str):
    """A predictor for evaluate_split that streams each clip through one Streamer, reset
    between clips (built, and its folded weights compiled, once)."""
    streamer = Streamer.for_mode(params, config.model, mode, key=jax.random.key(0),
                                 diffusion_config=config.diffusion)

    def predict(seq, key):
        del key  # the Streamer's own key, as a live stream has
        streamer.reset()
        return np.stack([np.asarray(streamer.push(f)) for f in np.asarray(seq["sparse"])])
    return predict


def main(argv: list[str] | None = None) -> int:
    machine.retain_freed_memory()
    p = argparse.ArgumentParser(prog="python -m experiments.streamer_quality",
                                description=__doc__.partition("\n\n")[0])
    p.add_argument("--checkpoint", required=True, help="a training workdir (bodiff demo's)")
    p.add_argument("--data", default="real", help="real (default), synthetic or a DIR")
    p.add_argument("--modes", nargs="+", default=["fast"], choices=sorted(STREAMER_MODES))
    p.add_argument("--sequences", type=int, default=20, help="test clips (default 20)")
    p.add_argument("--frames", type=int, default=240, help="frames a clip (default 240)")
    p.add_argument("--out", default="runs/streamer_quality")
    args = p.parse_args(argv)
    params, cfg, _ = E.load_model(args.checkpoint)
    data = E.resolve_data_dir(args.data)
    options = runs.demo_eval_options(max_sequences=args.sequences, max_frames=args.frames,
                                     fid=False)
    rows = {}
    offline = runs.evaluate_model(params, cfg, data, options, method="offline (50 steps)")
    rows[offline.method] = offline.overall
    for mode in args.modes:
        r = E.evaluate_split(streamer_predictor(params, cfg, mode), E.open_split(data, "test"),
                             method=f"Streamer {mode}", options=options)
        rows[r.method] = r.overall
    table = runs.simple_table(["Method"] + list(COLUMNS),
                              [[m] + [runs.fmt(o[c]) for c in COLUMNS] for m, o in rows.items()])
    text = (f"# Streamer quality\n\nCheckpoint `{args.checkpoint}`, data `{data}`, test split, "
            f"{args.sequences} clips of {args.frames} frames, raw (no filter, no tracker "
            f"fit). Machine: {runs.machine_info()}; JAX {jax.__version__}.\n\n{table}")
    out = Path(args.out)
    fileio.write_text(out / "table.md", text)
    fileio.write_json(out / "results.json", {"checkpoint": args.checkpoint, "data": str(data),
                                             "rows": rows, "machine": runs.machine_info()})
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
