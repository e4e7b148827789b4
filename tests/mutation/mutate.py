"""Mutation testing of the numerical core (a development command, not part of the test run).

    python -m tests.mutation.mutate                       # every module in MODULES
    python -m tests.mutation.mutate sampler schedule      # some of them
    python -m tests.mutation.mutate --list sampler        # print the mutants, run nothing
    python -m tests.mutation.mutate --wrong               # the curated wrong implementations

Each mutant is one AST change in one module: + <-> -, * <-> /, ** -> *, a comparison flipped
(< <-> <=, > <-> >=, == <-> !=), a unary minus dropped, a numeric constant changed
(0 -> 1, 1 -> 2, x -> 1.5 x, True <-> False). Code inside `raise` statements, docstrings and
f-strings is left alone (it only builds messages). The mutated module is written into a
scratch copy of the worktree (bodiff_jax/, tests/, pyproject.toml), and that module's test
selection (MODULES) runs there, entry by entry with `pytest -x` in a forked child (JAX and the
other heavy packages imported once, bodiff_jax fresh in every child), under a per-mutant
timeout, so every import sees the mutant. A mutant is killed when the tests fail (or time
out), and survives when they pass.

    python -m tests.mutation.mutate metrics --survivors-of run1.log   # re-run the survivors
    python -m tests.mutation.mutate --from-logs run1.log run2.log --report docs/mutation_testing.md

The report (docs/mutation_testing.md by default) lists the counts per module and each
surviving mutant with its line; equivalent mutants are justified in EQUIVALENT below, keyed
by (module, line text, mutation), and counted apart.

--wrong applies the hand-written wrong implementations of WRONG (the ones the reference
tests in tests/test_references.py and tests/test_unet_reference.py were written to catch)
one at a time and checks that their tests fail.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

# module (under bodiff_jax/) -> the tests that must kill its mutants, run one entry at a time in
# this order (fast targeted ones first) until one fails
R = "tests/test_references.py::"
MODULES: dict[str, list[str]] = {
    "smoothing": [R + "test_gaussian_kernel_is_the_sampled_normal_density",
                  R + "test_smooth_rotations_is_a_convolution_then_gram_schmidt",
                  "tests/test_smoothing.py"],
    "diffusion/schedule": [R + "test_schedule_tables_are_ho_et_al",
                           R + "test_cosine_betas_follow_nichol_dhariwal",
                           R + "test_cosine_schedule_hand_values",
                           R + "test_ddim_sigma_at_eta_1_is_the_posterior_variance",
                           "tests/test_schedule.py", "tests/test_sampler.py"],
    "diffusion/sampler": ["tests/test_sampler.py::test_step_options_defaults_are_the_official_run",
                          "tests/test_sampler.py::test_step_options_smallest_valid_values",
                          "tests/test_sampler.py::test_which_steps_add_noise",
                          "tests/test_sampler.py::"
                          "test_final_estimate_lands_on_the_x0_estimate_at_index_1",
                          R + "test_ddim_sampler_matches_the_ddim_paper_at_every_eta",
                          R + "test_ddim_sigma_at_eta_1_is_the_posterior_variance",
                          "tests/test_sampler.py"],
    "diffusion/gaussian": [R + "test_diffusion_training_loss_is_improved_ddpm_hybrid",
                           R + "test_ddim_sampler_matches_the_ddim_paper_at_every_eta",
                           "tests/test_sampler.py", "tests/test_losses.py"],
    "losses": [R + "test_diffusion_training_loss_is_improved_ddpm_hybrid",
               R + "test_pose_loss_terms_of_a_quarter_turn_of_the_root_by_hand",
               R + "test_avatarposer_loss_is_the_weighted_sum_of_independent_terms",
               "tests/test_losses.py", "tests/test_avatarposer.py"],
    "metrics": ["tests/test_metrics.py"],
    "rotations": ["tests/test_rotations.py"],
    "kinematics": ["tests/test_kinematics.py"],
    "tracking": ["tests/test_tracking.py"],
    "tracker_fit": ["tests/test_tracker_fit.py"],
}

# Mutants shown to be equivalent (no observable change), with the reason; see the report.
# Key: (module, the stripped source line, the mutation, its column).
_BUCKET = ("the length bucket only pads with the last frame, which the filter's edge padding "
           "repeats anyway, and the result is cropped: a bigger bucket changes the compiled "
           "shape, not a value")
EQUIVALENT: dict[tuple[str, str, str, int], str] = {
    ("smoothing", "size = max(16, 1 << (t - 1).bit_length())", "16 -> 17", 15): _BUCKET,
    ("smoothing", "size = max(16, 1 << (t - 1).bit_length())", "1 -> 2", 19): _BUCKET,
    ("smoothing", "size = max(16, 1 << (t - 1).bit_length())", "Sub -> Add", 25): _BUCKET,
    ("smoothing", "padded = jnp.concatenate([x, jnp.repeat(x[-1:], size - t, axis=0)], axis=0)",
     "Sub -> Add", 52): _BUCKET,
    ("diffusion/sampler",
     "jnp.any(chunk[1] > 0), run_chunk, lambda a, _: (a, None), acc, chunk", "Gt -> GtE", 24):
        "weights are 0 or 1: a chunk of padding alone is then computed with weight 0 instead "
        "of skipped, the same sum",
    ("diffusion/schedule", "if steps >= config.num_timesteps:", "GtE -> Gt", 7):
        "at steps == T the respacing keeps every step, and its betas 1 - abar_t / abar_{t-1} "
        "are the base betas to float64 round-off (1e-16), below the float32 tables' resolution",
    ("metrics", "if isinstance(value, (int, np.integer)) and decimals == 0:", "0 -> 1", 60):
        "no column has 1 decimal, and at 0 decimals an int prints the same on both paths "
        "(f'{12.0:.0f}' == '12')",
    ("metrics", "headers = [method_header] + [COLUMN_INFO.get(c, (c, 3))[0] for c in columns]",
     "3 -> 4", 56): "the default's decimals are not read here, only its header",
    ("diffusion/schedule", "@functools.lru_cache(maxsize=32)", "32 -> 33", 29):
        "a cache size: the same tables, one more cached",
}


# --------------------------------------------------------------------------- wrong implementations


@dataclasses.dataclass(frozen=True)
class Wrong:
    name: str
    module: str  # path under bodiff_jax/ without .py
    old: str  # a snippet of the module's source, replaced once
    new: str
    tests: list[str]
    what: str


WRONG = [
    Wrong("ddim-sigma-halved", "diffusion/sampler",
          "sigma = opts.eta * jnp.sqrt(", "sigma = 0.5 * opts.eta * jnp.sqrt(",
          ["tests/test_references.py"], "DDIM's sigma_t halved"),
    Wrong("smoother-box5", "smoothing",
          "    return taps / taps.sum()", "    return np.ones(5) / 5.0",
          ["tests/test_references.py::test_smooth_rotations_is_a_convolution_then_gram_schmidt"],
          "a 5-tap box filter instead of the Gaussian (smooth_rotations only)"),
    Wrong("smoother-no-gram-schmidt", "smoothing",
          "return rotations.matrix_to_sixd(rotations.sixd_to_matrix(mean))", "return mean",
          ["tests/test_references.py::test_smooth_rotations_is_a_convolution_then_gram_schmidt"],
          "the filtered 6D returned without re-orthonormalisation"),
    Wrong("cosine-is-1.3-linear", "diffusion/schedule",
          "    return np.asarray(betas, dtype=np.float64)",
          "    return 1.3 * linear_betas(num_timesteps)",
          ["tests/test_references.py"], "1.3x the linear betas as the cosine schedule"),
    Wrong("cosine-unclipped", "diffusion/schedule",
          "min(1.0 - alpha_bar((i + 1) / num_timesteps) / alpha_bar(i / num_timesteps), max_beta)",
          "min(1.0 - alpha_bar((i + 1) / num_timesteps) / alpha_bar(i / num_timesteps), 0.9999)",
          ["tests/test_references.py"], "cosine betas clipped at 0.9999 instead of 0.999"),
    Wrong("avatarposer-weights-swapped", "losses",
          'config.orient_weight * terms["orient_l1"] + config.rot_weight * terms["rot_l1"]',
          'config.rot_weight * terms["orient_l1"] + config.orient_weight * terms["rot_l1"]',
          ["tests/test_references.py"], "orientation and rotation weights swapped"),
    Wrong("avatarposer-position-l2", "losses",
          "pos = jnp.mean(jnp.abs(pos_pred - pos_gt))", "pos = jnp.mean((pos_pred - pos_gt) ** 2)",
          ["tests/test_references.py"], "squared position error instead of L1"),
    Wrong("unet-scale-not-one-plus", "models/unet",
          "self.norm2(h) * (1.0 + scale) + shift", "self.norm2(h) * scale + shift",
          ["tests/test_unet_reference.py"], "FiLM norm(h) * scale + shift (no 1 +)"),
    Wrong("unet-skip-concat-order", "models/unet",
          "jnp.concatenate([h, skips.pop()], axis=-1)", "jnp.concatenate([skips.pop(), h], axis=-1)",
          ["tests/test_unet_reference.py"], "skip connection concatenated before h"),
    Wrong("euler-extrinsic", "export",
          "        r = r @ rot_axis(_AXES[order[k]], angles[..., k])",
          "        r = rot_axis(_AXES[order[k]], angles[..., k]) @ r",
          ["tests/test_references.py"], "Euler angles composed extrinsically"),
    Wrong("euler-sign", "export",
          "sign = 1.0 if (j - i) % 3 == 1 else -1.0", "sign = 1.0",
          ["tests/test_references.py"], "Tait-Bryan sign of the acyclic orders dropped"),
    Wrong("quaternion-conjugate", "geometry_np",
          "np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),",
          "np.stack([1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y)], -1),",
          ["tests/test_references.py"], "quaternion_to_matrix's first row of the conjugate"),
    Wrong("slerp-is-nlerp", "geometry_np",
          "w0 = np.where(small, 1.0 - frac, np.sin((1.0 - frac) * omega) / so)",
          "w0 = 1.0 - frac + 0.0 * so",
          ["tests/test_references.py"], "slerp's first weight linear (nlerp)"),
]


# --------------------------------------------------------------------------- AST mutants


@dataclasses.dataclass(frozen=True)
class Mutant:
    module: str
    index: int  # the n-th mutable node in walk order
    lineno: int
    col: int
    kind: str  # e.g. "Add -> Sub"


_BINOP_SWAP = {ast.Add: ast.Sub, ast.Sub: ast.Add, ast.Mult: ast.Div, ast.Div: ast.Mult,
               ast.Pow: ast.Mult, ast.FloorDiv: ast.Div}
_CMP_SWAP = {ast.Lt: ast.LtE, ast.LtE: ast.Lt, ast.Gt: ast.GtE, ast.GtE: ast.Gt, ast.Eq: ast.NotEq,
             ast.NotEq: ast.Eq}


def _skipped_nodes(tree: ast.AST) -> set[int]:
    """ids of nodes inside raise statements, f-strings, docstrings and annotations."""
    skip: set[int] = set()

    def mark(node):
        for sub in ast.walk(node):
            skip.add(id(sub))

    for node in ast.walk(tree):
        if isinstance(node, (ast.Raise, ast.JoinedStr, ast.Assert)):
            mark(node)
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            for arg in node.args.args + node.args.kwonlyargs:
                if arg.annotation is not None:
                    mark(arg.annotation)
            if node.returns is not None:
                mark(node.returns)
        if isinstance(node, ast.AnnAssign):
            mark(node.annotation)
        if isinstance(node, (ast.Module, ast.FunctionDef, ast.ClassDef)) and node.body:
            first = node.body[0]
            if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant):
                mark(first)
    return skip


def _mutations(node: ast.AST) -> list[str]:
    if isinstance(node, ast.BinOp) and type(node.op) in _BINOP_SWAP:
        return [f"{type(node.op).__name__} -> {_BINOP_SWAP[type(node.op)].__name__}"]
    if isinstance(node, ast.Compare) and len(node.ops) == 1 and type(node.ops[0]) in _CMP_SWAP:
        return [f"{type(node.ops[0]).__name__} -> {_CMP_SWAP[type(node.ops[0])].__name__}"]
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub):
        return ["drop unary -"]
    if isinstance(node, ast.Constant) and type(node.value) in (int, float, bool):
        v = node.value
        if isinstance(v, bool):
            return [f"{v} -> {not v}"]
        if v == 0:
            return ["0 -> 1"]
        if v == 1:
            return ["1 -> 2"]
        return [f"{v!r} -> {v * 1.5!r}" if isinstance(v, float) else f"{v!r} -> {v + 1!r}"]
    return []


def _mutable(tree: ast.AST):
    skip = _skipped_nodes(tree)
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        for kind in _mutations(node):
            yield node, kind


def list_mutants(module: str) -> list[Mutant]:
    tree = ast.parse((ROOT / "bodiff_jax" / f"{module}.py").read_text())
    return [Mutant(module, i, n.lineno, n.col_offset, kind)
            for i, (n, kind) in enumerate(_mutable(tree))]


class _Apply(ast.NodeTransformer):
    def __init__(self, target: int):
        self.target = target

    def apply(self, tree):
        nodes = list(_mutable(tree))
        node, _kind = nodes[self.target]
        if isinstance(node, ast.BinOp):
            node.op = _BINOP_SWAP[type(node.op)]()
        elif isinstance(node, ast.Compare):
            node.ops = [_CMP_SWAP[type(node.ops[0])]()]
        elif isinstance(node, ast.UnaryOp):
            node.op = ast.UAdd()
        else:
            v = node.value
            node.value = (not v if isinstance(v, bool) else 1 if v == 0 else 2 if v == 1
                          else v * 1.5 if isinstance(v, float) else v + 1)
        return tree


def mutant_source(m: Mutant) -> str:
    tree = ast.parse((ROOT / "bodiff_jax" / f"{m.module}.py").read_text())
    return ast.unparse(ast.fix_missing_locations(_Apply(m.index).apply(tree)))


# --------------------------------------------------------------------------- running


def _scratch() -> Path:
    tmp = Path(tempfile.mkdtemp(prefix="bodiff-mutation-"))
    shutil.copytree(ROOT / "bodiff_jax", tmp / "bodiff_jax",
                    ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copytree(ROOT / "tests", tmp / "tests", ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "pyproject.toml", tmp / "pyproject.toml")
    return tmp


_PRELOAD = ("jax", "jax.numpy", "numpy", "scipy.ndimage", "scipy.spatial.transform", "flax.nnx",
            "optax", "chex", "hypothesis", "hypothesis.extra.numpy", "pytest")


def _preload() -> None:
    """Import the heavy third-party packages once in this process, so that each forked mutant
    run starts with them loaded (bodiff_jax itself is imported fresh in every child). Importing
    JAX starts no backend, so forking after it is safe."""
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    import importlib

    for name in _PRELOAD:
        importlib.import_module(name)


def run_tests(scratch: Path, tests: list[str], timeout: float) -> tuple[str, float]:
    """("killed" | "survived" | "timeout", seconds) for one `pytest -x` run in `scratch`, in a
    forked child (bodiff_jax imported from scratch), killed after `timeout` seconds."""
    import pytest

    start = time.monotonic()
    pid = os.fork()
    if pid == 0:  # child
        try:
            os.chdir(scratch)
            sys.path.insert(0, str(scratch))
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, 1)
            os.dup2(devnull, 2)
            rc = pytest.main(["-x", "-q", "-p", "no:cacheprovider", *tests])
        except BaseException:  # noqa: BLE001 - any failure to run counts as a kill
            rc = 99
        os._exit(int(rc))
    while True:
        done, status = os.waitpid(pid, os.WNOHANG)
        if done:
            code = os.waitstatus_to_exitcode(status)
            return ("survived" if code == 0 else "killed"), time.monotonic() - start
        if time.monotonic() - start > timeout:
            os.kill(pid, 9)
            os.waitpid(pid, 0)
            return "timeout", time.monotonic() - start
        time.sleep(0.05)


def run_stages(scratch: Path, stages: list[str], timeout: float) -> tuple[str, float]:
    """run_tests on each entry of `stages` in turn (pytest itself would reorder node ids by
    file), stopping at the first that fails: fast targeted tests kill most mutants first."""
    total = 0.0
    for stage in stages:
        status, secs = run_tests(scratch, [stage], timeout - total)
        total += secs
        if status != "survived":
            return status, total
    return "survived", total


def run_module(module: str, timeout: float, log, only=None) -> list[tuple[Mutant, str, float]]:
    scratch = _scratch()
    target = scratch / "bodiff_jax" / f"{module}.py"
    original = target.read_text()
    results = []
    try:
        status, secs = run_stages(scratch, MODULES[module], timeout * 3)
        if status != "survived":
            raise SystemExit(f"{module}: the unmutated tests fail ({status}); fix them first")
        for m in list_mutants(module):
            if only is not None and (m.lineno, m.col, m.kind) not in only:
                continue
            if _key(module, m) in EQUIVALENT:  # justified once, not re-run
                results.append((m, "survived", 0.0))
                log(f"{module}:{m.lineno}:{m.col} {m.kind}: equivalent (not run)")
                continue
            target.write_text(mutant_source(m))
            status, secs = run_stages(scratch, MODULES[module], timeout)
            results.append((m, status, secs))
            log(f"{module}:{m.lineno}:{m.col} {m.kind}: {status} ({secs:.0f} s)")
        target.write_text(original)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    return results


def run_wrong(timeout: float, log) -> list[tuple[Wrong, str]]:
    scratch = _scratch()
    out = []
    try:
        for w in WRONG:
            target = scratch / "bodiff_jax" / f"{w.module}.py"
            original = target.read_text()
            if original.count(w.old) != 1:
                raise SystemExit(f"{w.name}: snippet not found once in {w.module}.py")
            target.write_text(original.replace(w.old, w.new))
            status, secs = run_tests(scratch, w.tests, timeout)
            target.write_text(original)
            out.append((w, status))
            log(f"{w.name}: {status} ({secs:.0f} s)")
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    return out


def _line(module: str, lineno: int) -> str:
    return (ROOT / "bodiff_jax" / f"{module}.py").read_text().splitlines()[lineno - 1].strip()


def _parse_logs(paths: list[Path]) -> dict[str, list]:
    """Results from the lines run_module logs ("module:line:col kind: status (n s)")."""
    results: dict[str, list] = {}
    first_log: dict[str, int] = {}  # module -> the log that lists all its mutants
    for n_log, path in enumerate(paths):
        updated: set[int] = set()
        for text in path.read_text().splitlines():
            head, sep, rest = text.partition(": ")
            if not sep or head.count(":") != 2 or " " not in head:
                continue
            where, kind = head.split(" ", 1)
            module, line, col = where.split(":")
            status = rest.split(" ")[0]
            status = "survived" if status == "equivalent" else status
            m = Mutant(module, -1, int(line), int(col), kind)
            rows = results.setdefault(module, [])
            if first_log.setdefault(module, n_log) == n_log:
                rows.append((m, status, 0.0))
                continue
            # a later log re-ran survivors: it updates the first not yet updated survivor
            # with this line, column and mutation (nested operators can share all three)
            for k, (old, old_status, _) in enumerate(rows):
                if (k not in updated and old_status == "survived"
                        and (old.lineno, old.col, old.kind) == (m.lineno, m.col, m.kind)):
                    rows[k] = (old, status, 0.0)
                    updated.add(k)
                    break
    return results


def _key(module: str, m: Mutant) -> tuple[str, str, str, int]:
    return module, _line(module, m.lineno), m.kind, m.col


def report(results: dict[str, list], path: Path, command: str) -> None:
    rows, survivors = [], []
    for module, res in results.items():
        killed = sum(s in ("killed", "timeout") for _, s, _ in res)
        equiv = [(m, s) for m, s, _ in res if s == "survived"
                 and _key(module, m) in EQUIVALENT]
        alive = [(m, s) for m, s, _ in res if s == "survived"
                 and _key(module, m) not in EQUIVALENT]
        total = len(list_mutants(module))
        rows.append(f"| {module} | {total} | {killed} | {len(equiv)} | {len(alive)} "
                    f"| {total - len(res)} |")
        survivors += [(module, m, False) for m, _ in alive]
        survivors += [(module, m, True) for m, _ in equiv]
    lines = ["# Mutation testing", "",
             ("Generated by `tests/mutation/mutate.py` (a development command, not part of the "
             "test run). Each mutant is one AST change (+/-, * and /, ** -> *, a flipped "
             "comparison, a dropped unary minus, a changed constant) in one module, run "
             "against that module's tests (`MODULES` in mutate.py) with `pytest -x`; killed "
             "means the tests failed or timed out. Equivalent mutants are justified in "
             "`EQUIVALENT` and not re-run."), "",
             f"Command: `{command}`", "",
             "| module | mutants | killed | equivalent | survived | not run yet |",
             "|---|---|---|---|---|---|", *rows,
             *[f"| {m} | {len(list_mutants(m))} | - | - | - | {len(list_mutants(m))} |"
               for m in MODULES if m not in results], ""]
    if survivors:
        lines += ["## Surviving and equivalent mutants", "",
                  "| module | line:col | mutation | source | note |", "|---|---|---|---|---|"]
        for module, m, eq in survivors:
            text = _line(module, m.lineno).replace("|", "\\|")
            note = EQUIVALENT.get(_key(module, m), "survives") if eq \
                else "survives"
            lines.append(f"| {module} | {m.lineno}:{m.col} | {m.kind} | `{text}` | {note} |")
    lines += ["", "## Wrong implementations", "",
              ("`python -m tests.mutation.mutate --wrong` swaps in each of these hand-written "
              "wrong versions (a source replacement in a scratch copy) and requires its tests "
              "to fail:"), "", "| name | module | wrong version | tests |", "|---|---|---|---|"]
    for w in WRONG:
        lines.append(f"| {w.name} | {w.module} | {w.what} | {', '.join(w.tests)} |")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("modules", nargs="*", help=f"some of {list(MODULES)} (default: all)")
    ap.add_argument("--list", action="store_true", help="print the mutants, run nothing")
    ap.add_argument("--wrong", action="store_true", help="run the curated wrong implementations")
    ap.add_argument("--timeout", type=float, default=120.0, help="seconds per mutant")
    ap.add_argument("--report", type=Path, default=None,
                    help="markdown table of the results (default: print only)")
    ap.add_argument("--survivors-of", nargs="+", type=Path, default=None, metavar="LOG",
                    help="run only the mutants that survived in these logs (after adding tests)")
    ap.add_argument("--from-logs", nargs="+", type=Path, default=None, metavar="LOG",
                    help="write --report from the printed logs of earlier runs, run nothing")
    args = ap.parse_args(argv)
    mods = args.modules or list(MODULES)
    bad = [m for m in mods if m not in MODULES]
    if bad:
        ap.error(f"unknown modules {bad}; choose from {list(MODULES)}")

    def log(msg):
        print(msg, flush=True)

    if not args.list:
        _preload()

    if args.from_logs:
        results = _parse_logs(args.from_logs)
        report(results, args.report or ROOT / "docs" / "mutation_testing.md",
               "python -m tests.mutation.mutate " + " ".join(results))
        return 0
    if args.wrong:
        res = run_wrong(args.timeout, log)
        missed = [w.name for w, s in res if s == "survived"]
        print(f"{len(res) - len(missed)}/{len(res)} wrong implementations caught; missed: {missed}")
        return 1 if missed else 0
    if args.list:
        for mod in mods:
            for m in list_mutants(mod):
                print(f"{mod}:{m.lineno}:{m.col} {m.kind}   {_line(mod, m.lineno)}")
        return 0
    only = None
    if args.survivors_of:
        only = {mod: {(m.lineno, m.col, m.kind) for m, s, _ in res if s == "survived"}
                for mod, res in _parse_logs(args.survivors_of).items()}
    results = {mod: run_module(mod, args.timeout, log,
                               None if only is None else only.get(mod, set())) for mod in mods}
    for mod, res in results.items():
        alive = sum(s == "survived" and _key(mod, m) not in EQUIVALENT for m, s, _ in res)
        equiv = sum(s == "survived" and _key(mod, m) in EQUIVALENT for m, s, _ in res)
        print(f"{mod}: {len(res)} mutants, {len(res) - alive - equiv} killed, "
              f"{equiv} equivalent, {alive} survived")
    if args.report:
        report(results, args.report, "python -m tests.mutation.mutate " + " ".join(mods))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
