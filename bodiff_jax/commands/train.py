"""`bodiff train`: train a model from a named config with dotted overrides.

    bodiff train --config tiny --workdir runs/tiny
    bodiff train --config tiny --workdir runs/t1 --budget-s 300    # 5 min of training
    bodiff train --config tiny --workdir runs/t2 --train.lr 3e-5 --train.num_steps 200 \\
        --model.width 96 --model.heads 4
    bodiff train --config runs/tiny/config.json --workdir runs/tiny   # a saved config
    bodiff train --config official --print-config                      # resolve, print, exit

Every field of the config's dataclasses is an option `--<section>.<field>` (sections: name,
model, diffusion, data, train), parsed with the field's type: ints, floats, booleans
(true/false), `none` for optional fields, choices for Literal fields, comma lists for tuples.
`bodiff train --config X --help` lists them with X's values. A plain argparse parser built from
the dataclass fields (rather than tyro) keeps the options flat and the model section typed by
whichever model config the chosen experiment uses.
"""

from __future__ import annotations

import argparse
import json
import sys

from bodiff_jax import config as config_lib

SECTIONS = ("model", "diffusion", "data", "train")


def _base_parser(add_help: bool) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="bodiff train", add_help=add_help,
        description="Train a model (BoDiffusion, baselines) from a config in experiments/configs; "
                    "resumes automatically from the checkpoints in --workdir.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="Every config field is an option --<section>.<field> VALUE (see above).",
    )
    parser.add_argument("--config", default="tiny",
                        help="config name in experiments/configs (tiny, official, ...) or a "
                             "config.json path (default: tiny)")
    parser.add_argument("--workdir", help="output directory (checkpoints, logs); required to "
                                          "train")
    parser.add_argument("--budget-s", type=float, default=None, metavar="S",
                        help="seconds of training (the clock starts after the first step has "
                             "compiled; the lr schedule is laid over the steps that fit): "
                             "the same as --train.time_budget_s S")
    parser.add_argument("--print-config", action="store_true",
                        help="print the resolved config as JSON and exit")
    return parser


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
        for name, tp in config_lib.field_types(type(obj)).items():
            dest = f"ovr__{section}__{name}"
            types[dest] = tp
            group.add_argument(f"--{section}.{name}", dest=dest, default=None,
                               metavar="V", help=f"{_type_name(tp)} (now {getattr(obj, name)!r})")
    return types


def resolve_config(argv: list[str]):
    """(ExperimentConfig with overrides applied, parsed namespace). Raises SystemExit on bad
    options (argparse) and ValueError on bad values."""
    from experiments.configs import get_config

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


def main(argv: list[str]) -> int:
    try:
        cfg, args = resolve_config(argv)
    except ValueError as err:
        print(f"bodiff train: {err}", file=sys.stderr)
        return 2
    if args.print_config:
        print(json.dumps(config_lib.to_dict(cfg), indent=2))
        return 0
    if not args.workdir:
        print("bodiff train: --workdir is required (or --print-config)", file=sys.stderr)
        return 2
    from bodiff_jax.train import train_and_evaluate

    state = train_and_evaluate(cfg, args.workdir)
    print(f"[train] done at step {int(state.step)}; checkpoints in {args.workdir}/checkpoints")
    return 0


__all__ = ["main", "resolve_config"]
