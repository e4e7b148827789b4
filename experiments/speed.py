"""Paper A.3: the time of one forward pass at W = 41 and of a whole 50-step sampling, measured
on the machine this runs on.

    python -m experiments.speed                     # official sizes + the CPU-sized models
    python -m experiments.speed --repeats 50 --unet
    python -m experiments.speed --tiny-test         # tiny models, 2 repeats (a smoke test)

Rows (random-init weights; timing does not depend on training):
- BoDiffusion (official DiT 12 x 384) and the CPU-sized DiT: one denoiser forward on one
  41-frame window (batch 1), and one whole sampling of a 41-frame window with the official
  sampler at 50 steps (49 reverse steps, what the paper's "50 steps" runs) and with 50 DDIM
  steps.
- AvatarPoser (4.1 M) and AvatarPoser-Large (22.4 M), and the CPU-sized AvatarPoser: one
  forward on a 41-frame window (one pose; AvatarPoser needs no sampling).
- with --unet: BoDiffusion-UNet (base 64, 21.7 M).

Each figure is the min and median of --repeats timed calls after a first, compiling call
(whose time is reported as "first call"). The machine (CPU model, cores, load, JAX backend)
is printed with the table; the paper's figures (a GPU) are printed beside. Writes table.md and
results.json to the run directory (default runs/experiments/speed).
"""

from __future__ import annotations

import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from bodiff_jax import machine, models, runs
from bodiff_jax.configs import recipes
from bodiff_jax.evaluation.published import PUBLISHED_SPEED
from experiments import common

NAME = "speed"


def _models(args):
    from bodiff_jax.models import DiTConfig
    from bodiff_jax.models.avatarposer import AvatarPoserConfig

    if args.tiny_test:
        out = [("BoDiffusion (tiny)", recipes.bodiffusion_model(tiny_test=True)),
               ("AvatarPoser (tiny)", recipes.avatarposer_model(tiny_test=True))]
    else:
        out = [("BoDiffusion (official DiT)", DiTConfig.official()),
               ("BoDiffusion (CPU size)", recipes.bodiffusion_model(size="cpu")),
               ("AvatarPoser", AvatarPoserConfig.single_frame()),
               ("AvatarPoser-Large", AvatarPoserConfig.large()),
               ("AvatarPoser (CPU size)", recipes.avatarposer_model(size="cpu"))]
    if args.unet:
        from bodiff_jax.models.unet import UNetConfig

        out.append(("BoDiffusion-UNet", UNetConfig()))
    return out


def _forward_fn(config, params, window: int, batch: int):
    key_x, key_s = jax.random.split(jax.random.key(1))
    sparse = jax.random.normal(key_s, (batch, window, 54), jnp.float32)
    if not models.is_denoiser(config):
        fn = jax.jit(models.regress, static_argnums=1)
        return lambda: fn(params, config, sparse)
    x_t = jax.random.normal(key_x, (batch, window, 22, 6), jnp.float32)
    t = jnp.full((batch,), 500, jnp.int32)
    fn = jax.jit(models.denoise, static_argnums=1)
    return lambda: fn(params, config, x_t, t, sparse)


def _sample_fn(config, params, window: int, steps: int, sampler: str):
    from bodiff_jax.inference.sequence import sample_sequence

    sparse = np.asarray(jax.random.normal(jax.random.key(2), (window, 54)), np.float32)
    return lambda: sample_sequence(params, config, sparse, jax.random.key(3), steps=steps,
                                   sampler=sampler)


def _measure(fn, repeats: int) -> dict:
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    lo, med, times = common.timed(fn, repeats)
    return {"first_s": first, "min_s": lo, "median_s": med, "times_s": times}


def _ms(row: dict | None) -> str:
    if row is None:
        return "-"
    return f"{row['min_s'] * 1e3:.2f} / {row['median_s'] * 1e3:.2f}"


def main(argv: list[str] | None = None) -> int:
    machine.retain_freed_memory()  # as `bodiff` does, before JAX starts its threads
    parser = common.base_parser(NAME, __doc__)
    parser.add_argument("--repeats", type=int, default=20, help="timed forward calls")
    parser.add_argument("--sample-repeats", type=int, default=5, help="timed samplings")
    parser.add_argument("--batch", type=int, default=1, help="windows a forward (default 1)")
    parser.add_argument("--window", type=int, default=41)
    parser.add_argument("--unet", action="store_true", help="also time BoDiffusion-UNet")
    args = parser.parse_args(argv)
    if args.tiny_test:
        args.repeats, args.sample_repeats = min(args.repeats, 2), min(args.sample_repeats, 1)
    steps = 2 if args.tiny_test else 50
    out = common.run_dir(args, NAME)
    machine_line = runs.machine_info()
    runs.say(f"[speed] {machine_line}", args)

    rows, info = [], {}
    for label, config in _models(args):
        if getattr(config, "window", args.window) != args.window:
            import dataclasses

            config = dataclasses.replace(config, window=args.window)
        params = models.init_params(jax.random.key(0), config)
        n_params = models.count_params(params)
        runs.say(f"[speed] {label}: {n_params:,} parameters", args)
        entry = {"params": n_params,
                 "forward": _measure(_forward_fn(config, params, args.window, args.batch),
                                     args.repeats)}
        if models.is_denoiser(config):
            for sampler in ("official",) if args.tiny_test else ("official", "ddim"):
                entry[f"sample_{sampler}"] = _measure(
                    _sample_fn(config, params, args.window, steps, sampler), args.sample_repeats)
        info[label] = entry
        rows.append([label, f"{n_params:,}", _ms(entry["forward"]),
                     f"{entry['forward']['first_s']:.2f}",
                     _ms(entry.get("sample_official")), _ms(entry.get("sample_ddim"))])
        runs.say(f"[speed] {label}: forward {_ms(entry['forward'])} ms (min / median)", args)

    table = runs.simple_table(
        ["Model", "parameters", f"forward W={args.window} B={args.batch} [ms] min / median",
         "first call (compile) [s]", f"sampling {steps} steps official [ms]",
         f"sampling {steps} steps DDIM [ms]"], rows)
    published = runs.simple_table(
        ["Paper (A.3, a GPU)", "forward W=41 [ms]", "50-step sampling [ms]"],
        [["BoDiffusion", f"{PUBLISHED_SPEED['bodiffusion_forward_s'] * 1e3:.0f}",
          f"{PUBLISHED_SPEED['bodiffusion_50_steps_s'] * 1e3:.0f}"],
         ["AvatarPoser", f"{PUBLISHED_SPEED['avatarposer_forward_s'] * 1e3:.0f}", "-"]])
    sections = [
        f"Machine: {machine_line}.\n",
        f"Min / median of {args.repeats} forwards and {args.sample_repeats} samplings after a "
        f"compiling first call; random-init weights; sampling = one {args.window}-frame window "
        f"({'official: ' + str(max(1, (999 * steps) // 1000)) + ' reverse steps'}; DDIM: "
        f"{steps})" + (" (TINY TEST: tiny models)" if args.tiny_test else "") + ".\n",
        "## Ours\n", table,
        "## Published\n", published,
    ]
    common.write_table(out, title="Speed (paper A.3)", sections=sections,
                       results={"machine": machine_line, "window": args.window, "batch": args.batch,
                                "steps": steps, "models": info, "published": PUBLISHED_SPEED,
                                "tiny_test": bool(args.tiny_test)})
    return 0


if __name__ == "__main__":
    sys.exit(main())
