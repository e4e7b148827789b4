"""`bodiff train`: train a model from a named config with dotted overrides.

    bodiff train --config tiny --workdir runs/tiny
    bodiff train --config tiny --workdir runs/t1 --budget-s 300    # 5 min of training
    bodiff train --config tiny --workdir runs/t2 --train.lr 3e-5 --train.num-steps 200 \\
        --model.width 96 --model.heads 4
    bodiff train --config official --workdir runs/official --data prepared/p1 --quiet
    bodiff train --config runs/tiny/config.json --workdir runs/tiny   # a saved config
    srun bodiff train --config official --workdir /shared/run --data /shared/p1   # SLURM
    bodiff train --config official --workdir /shared/run --data /shared/p1 \\
        --coordinator node0:1234 --num-processes 2 --process-id 0     # on each host, its id
    bodiff train --config official --print-config                      # resolve, print, exit

Every field of the config's dataclasses is an option `--<section>.<field>` (sections: name,
model, diffusion, data, train) with hyphens (`--train.time-budget-s`; the field's own name
`--train.time-budget-s` is accepted too), parsed with the field's type: ints, floats, booleans
(true/false), `none` for optional fields, choices for Literal fields, comma lists for tuples.
Nested sections take one more dot (`--data.augment.mirror-prob 0.5`,
`--data.augment.stretch 0.8,1.25`). `--data DIR` is `--data.root DIR`, `--quiet` is
`--train.progress-bar false`. Before anything in --workdir is written, a workdir that holds
checkpoints is checked against the config: a changed model, diffusion or data section (its
window, its augmentation) is refused (exit status 2) instead of overwritten.
`bodiff train --config X --help` lists them with X's values. A plain argparse parser built from
the dataclass fields (rather than tyro) keeps the options flat and the model section typed by
whichever model config the chosen experiment uses.

Several processes (hosts, or one process per GPU) train one model when each is started with
the same config and --workdir (a shared file system) and --coordinator HOST:PORT (process
0's address and a free port), --num-processes N and its own --process-id I; without the
options they are taken from JAX_COORDINATOR_ADDRESS / JAX_NUM_PROCESSES / JAX_PROCESS_ID,
a SLURM step (srun) or Open MPI (mpirun). The global batch is --train.batch-size x all
devices; process 0 writes the logs, metrics and checkpoints' manifests (docs/distributed.md).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

from bodiff_jax import config as config_lib
from bodiff_jax.commands import _common as C
from bodiff_jax.errors import UserError

SECTIONS = ("model", "diffusion", "data", "train")


def _base_parser(add_help: bool) -> argparse.ArgumentParser:
    _, examples, notes = C.split_doc(__doc__)
    parser = C.make_parser(
        "bodiff train",
        "Train a model (BoDiffusion, baselines) from a config in bodiff_jax/configs;\nresumes "
        "automatically from the checkpoints in --workdir.", examples, notes=notes,
        add_help=add_help)
    parser.add_argument("--config", default="tiny",
                        help="config name in bodiff_jax/configs (tiny, official, "
                             "demo_bodiffusion, demo_avatarposer, unet) or a config.json path")
    parser.add_argument("--workdir", help="output directory (checkpoints, logs); required to "
                                          "train")
    parser.add_argument("--budget-s", type=float, default=None, metavar="S",
                        help="seconds of training (the clock starts after the first step has "
                             "compiled; the lr schedule is laid over the steps that fit): "
                             "the same as --train.time-budget-s S")
    parser.add_argument("--print-config", action="store_true",
                        help="print the resolved config as JSON and exit")
    parser.add_argument("--restart", action="store_true",
                        help="start again at step 0 when every checkpoint step in --workdir is "
                             "damaged (refused otherwise)")
    from bodiff_jax.training import distributed as D

    group = parser.add_argument_group(
        "several processes (default: JAX_COORDINATOR_ADDRESS / JAX_NUM_PROCESSES / "
        "JAX_PROCESS_ID, SLURM, Open MPI; else one process)")
    group.add_argument("--coordinator", metavar="HOST:PORT", default=None,
                       help="address of process 0 and a free port, the same for all processes")
    group.add_argument("--num-processes", type=int, metavar="N", default=None,
                       help="number of processes training together")
    group.add_argument("--process-id", type=int, metavar="I", default=None,
                       help="this process's id, 0 <= I < N (process 0 is the coordinator)")
    group.add_argument("--init-timeout-s", type=int, metavar="S",
                       default=D.DEFAULT_INIT_TIMEOUT_S,
                       help="seconds to wait for all processes to connect")
    group.add_argument("--heartbeat-timeout-s", type=int, metavar="S",
                       default=D.DEFAULT_HEARTBEAT_TIMEOUT_S,
                       help="seconds of silence after which a process counts as dead (the "
                            "others then stop)")
    return parser


def distributed_settings(args: argparse.Namespace, environ=None):
    """The DistributedSettings of parsed `bodiff train` options and `environ` (default
    os.environ): bodiff_jax.training.distributed.resolve. Raises UserError naming the option."""
    import os

    from bodiff_jax.training import distributed as D

    options = D.DistributedOptions(
        coordinator=args.coordinator, num_processes=args.num_processes,
        process_id=args.process_id, init_timeout_s=args.init_timeout_s,
        heartbeat_timeout_s=args.heartbeat_timeout_s)
    return D.resolve(options, os.environ if environ is None else environ)


def _type_name(tp) -> str:
    """'int', 'float or none', 'constant|cosine', ... for the help text."""
    import typing

    if typing.get_origin(tp) is typing.Literal:
        return "|".join(map(str, typing.get_args(tp)))
    args = typing.get_args(tp)
    if args and type(None) in args:
        return " or ".join(_type_name(a) for a in args if a is not type(None)) + " or none"
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def _add_field_options(parser: argparse.ArgumentParser, cfg) -> dict[str, object]:
    """One option per config field; returns dest -> field type."""
    types: dict[str, object] = {}
    group = parser.add_argument_group("experiment")
    group.add_argument("--name", dest="ovr__name", metavar="STR", default=None,
                       help=f"experiment name (now {cfg.name!r})")
    types["ovr__name"] = str
    for section in SECTIONS:
        obj = getattr(cfg, section)
        group = parser.add_argument_group(f"{section} ({type(obj).__name__})")
        fields = [(name, tp, getattr(obj, name))
                  for name, tp in config_lib.field_types(type(obj)).items()]
        while fields:
            name, tp, value = fields.pop(0)
            if dataclasses.is_dataclass(value):  # a nested config (data.augment): its fields
                fields[:0] = [(f"{name}.{n}", t, getattr(value, n))
                              for n, t in config_lib.field_types(type(value)).items()]
                continue
            dest = f"ovr__{section}__{name.replace('.', '__')}"
            types[dest] = tp
            flag = f"--{section}.{name.replace('_', '-')}"
            group.add_argument(flag, dest=dest, default=None,
                               metavar="V", help=f"{_type_name(tp)} (now {value!r})")
    short = parser.add_argument_group("short forms")
    if "ovr__data__root" in types:
        short.add_argument("--data", dest="ovr__data__root", default=argparse.SUPPRESS,
                           metavar="DIR", help="= --data.root DIR: a prepared data directory")
    if "ovr__train__progress_bar" in types:
        short.add_argument("--quiet", dest="ovr__train__progress_bar", action="store_const",
                           const="false", default=argparse.SUPPRESS,
                           help="= --train.progress-bar false: no progress bar")
    return types


def resolve_config(argv: list[str]):
    """(ExperimentConfig with overrides applied, parsed namespace). Raises SystemExit on bad
    options (argparse) and ValueError on bad values."""
    from bodiff_jax.configs import get_config

    known, _ = _base_parser(add_help=False).parse_known_args(argv)
    cfg = get_config(known.config)
    parser = _base_parser(add_help=True)
    types = _add_field_options(parser, cfg)
    args = parser.parse_args(argv)
    overrides = {}
    for dest, tp in types.items():
        text = getattr(args, dest)
        if text is None:
            continue
        key = dest.removeprefix("ovr__").replace("__", ".")
        overrides[key] = config_lib.parse_value(text, tp, where=f"--{key}")
    if args.budget_s is not None:
        if not args.budget_s > 0:
            raise ValueError(f"--budget-s must be > 0, got {args.budget_s}")
        overrides["train.time_budget_s"] = args.budget_s
    return config_lib.apply_overrides(cfg, overrides), args


def check_resumable(cfg, workdir: str | Path) -> Path | None:
    """Before anything in `workdir` is written: the newest committed step (None if there is
    none) must have been trained with the same model, diffusion and data window as `cfg`;
    raises UserError naming every difference otherwise. A damaged step is left to training
    (which skips it)."""
    from bodiff_jax.training import checkpoint as ckpt_lib

    ckpts = Path(workdir) / "checkpoints"
    if not ckpts.is_dir():
        return None
    try:
        step_dir = ckpt_lib.find_checkpoint_dir(ckpts)
    except FileNotFoundError:
        return None
    try:
        saved = ckpt_lib.read_config(step_dir)
    except ckpt_lib.CorruptCheckpointError:
        return None
    except ckpt_lib.CheckpointMismatchError as err:
        raise UserError(f"--workdir {workdir}: {err}") from err
    try:
        ckpt_lib.check_config(saved, cfg, step_dir)
    except ckpt_lib.CheckpointMismatchError as err:
        raise UserError(f"--workdir {workdir}: cannot resume: {err} (the checkpoint's config: "
                        f"--config {Path(workdir) / 'config.json'})") from err
    return step_dir


def main(argv: list[str] | None = None) -> int:
    """`bodiff train`: exit status 0, or 2 with one line on stderr for a user error. In a
    multi-process run that lost another process: one line and exit status 1 at once (the
    distributed runtime's shutdown would otherwise wait for the lost process, then abort)."""
    from bodiff_jax.training import distributed as D
    from bodiff_jax.commands import _common

    try:
        return _common.run_command("bodiff train", _main, argv)
    except D.PeerLostError as err:
        if _common.DEBUG:
            raise
        D.exit_lost("bodiff train", err)


def _main(argv: list[str]) -> int:
    try:
        cfg, args = resolve_config(argv)
    except UserError:
        raise
    except ValueError as err:
        raise UserError(str(err)) from err
    if args.print_config:
        print(json.dumps(config_lib.to_dict(cfg), indent=2))
        return 0
    if not args.workdir:
        raise UserError("--workdir is required (or --print-config)")
    settings = distributed_settings(args)  # before any work: a bad id is one line
    if cfg.data.root is not None and not Path(cfg.data.root).expanduser().is_dir():
        raise UserError(f"--data {cfg.data.root}: no such directory (expected the --out of "
                        "`bodiff prepare`)")
    C.check_writable_dir(args.workdir, "--workdir")
    resumed = check_resumable(cfg, args.workdir)
    if resumed is not None and settings.process_id == 0:
        print(f"[train] resuming {args.workdir} from {resumed.name} (config checked)",
              file=sys.stderr, flush=True)
    from bodiff_jax.training import checkpoint as ckpt_lib
    from bodiff_jax.training import distributed as D
    from bodiff_jax.training.train import train_and_evaluate

    if settings.distributed:
        if settings.process_id == 0:
            print(f"[train] {settings.describe()}: waiting for all processes to connect "
                  f"(up to {settings.init_timeout_s} s)", file=sys.stderr, flush=True)
        D.initialize(settings, prog="bodiff train")
    try:
        state = train_and_evaluate(cfg, args.workdir, restart=args.restart,
                                   distributed=settings)
    except ckpt_lib.CheckpointMismatchError as err:
        raise UserError(f"--workdir {args.workdir}: cannot resume: {err}") from err
    if settings.process_id == 0:
        print(f"[train] done at step {int(state.step)}; checkpoints in "
              f"{args.workdir}/checkpoints")
    return 0


__all__ = ["distributed_settings", "main", "resolve_config"]
