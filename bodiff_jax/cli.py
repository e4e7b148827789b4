"""The `bodiff` command: a thin dispatcher to `bodiff_jax.commands.<name>.main(argv)`.

Each subcommand lives in its own module and parses its own arguments, so `bodiff --help`
imports nothing heavy. `python -m bodiff_jax <cmd>` is the same entry point.

Exit status: 0 done; 2 a user error (bad option, path or value; a `UserError`): one line on
stderr; 1 an internal failure: one line naming the exception and asking for --debug, which
shows the traceback (of user errors too); 130 interrupted.
"""

from __future__ import annotations

import importlib
import sys

from bodiff_jax.errors import EXIT_INTERNAL, EXIT_USER, UserError

# name -> one-line description (kept here so `bodiff --help` needs no imports)
COMMANDS: dict[str, str] = {
    "demo": "build the synthetic set, train BoDiffusion and AvatarPoser briefly, evaluate, animate",
    "prepare": "turn AMASS (or synthetic) .npz files into training/test arrays",
    "train": "train a model from a config (`--config tiny`, official, demo_bodiffusion, ...)",
    "evaluate": "evaluate a checkpoint on a prepared split (metrics JSON + Markdown)",
    "sample": "sample full-body motion for a sparse signal or an AMASS file",
    "stream": "online streaming from tracker frames (stdin JSON lines, UDP, or a recording)",
    "signal": "the (T, 54) sparse signal of an AMASS .npz or a BVH file (Z-up, 60 fps)",
    "bench": "run the benchmarks in benchmarks/ (source checkout)",
    "fk": "forward kinematics of a procedural motion and its sparse signal (--out FILE.npy)",
}


def _usage() -> str:
    lines = ["usage: bodiff <command> [options]", "", "commands:"]
    width = max(len(n) for n in COMMANDS)
    for name, desc in COMMANDS.items():
        lines.append(f"  {name:<{width}}  {desc}")
    lines += ["", "options:", "  -h, --help     this message", "  -V, --version  the version",
              "", "`bodiff <command> --help` shows a command's options;",
              "`--debug` shows the traceback of an error."]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """`bodiff <command> [options]`: the exit status (0, 1 internal, 2 user error, 130)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0
    if argv[0] in ("-V", "--version"):
        from bodiff_jax import __version__

        print(__version__)
        return 0
    debug = "--debug" in argv
    if debug:
        argv.remove("--debug")
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"bodiff: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    from bodiff_jax.machine import retain_freed_memory

    retain_freed_memory()  # before JAX starts its threads: steps re-use their memory
    try:
        from bodiff_jax.commands import _common

        _common.DEBUG = debug  # user errors re-raised (traceback) under --debug only
        try:
            module = importlib.import_module(f"bodiff_jax.commands.{name}")
            result = module.main(rest)
        finally:
            _common.DEBUG = False
    except KeyboardInterrupt:
        print(f"bodiff {name}: interrupted", file=sys.stderr)
        return 130
    except SystemExit as exc:  # argparse: --help (0) or a usage error (2), already printed
        return exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    except UserError as err:
        if debug:
            raise
        print(f"bodiff {name}: error: {_one_line(err)}", file=sys.stderr)
        return EXIT_USER
    except Exception as err:
        if debug:
            raise
        print(f"bodiff {name}: internal error: {type(err).__name__}: {_one_line(err)} "
              f"(run again with --debug for the traceback)", file=sys.stderr)
        return EXIT_INTERNAL
    return int(result or 0)


def _one_line(err: BaseException) -> str:
    text = " ".join(str(err).split())
    return text if len(text) <= 2000 else text[:1997] + "..."


if __name__ == "__main__":
    sys.exit(main())
