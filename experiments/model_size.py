"""Paper A.4: parameters and the compute of one forward pass of each model.

    python -m experiments.model_size                 # the published sizes + the CPU sizes
    python -m experiments.model_size --tiny-test     # tiny models (a smoke test)

For each model (one 41-frame window, batch 1): the parameter count, and the multiply-
accumulates (MACs) of one forward three ways:
- "XLA": `jax.jit(forward).lower(...).compile().cost_analysis()["flops"]` / 2 (XLA counts a
  multiply-add as 2 flops, and also counts element-wise ops, so it is a little higher);
- "jaxpr": the MACs of every dot_general / conv in the traced program (exact for matmuls);
- "formula": by hand from the architecture (DiT and AvatarPoser: see _dit_macs and
  _avatarposer_macs).
The paper's "GFLOPs" (0.16 for AvatarPoser, 0.91 for Large) are MACs; GFLOPs here are
2 x MACs. Nothing is allocated: shapes only (jax.eval_shape). Writes table.md and
results.json to the run directory (default runs/experiments/model_size).

Expected: official DiT 21,942,270 parameters and about 0.48 G MACs; AvatarPoser 4.12 M and
about 0.16 G; AvatarPoser-Large 22.39 M and about 0.91 G.
"""

from __future__ import annotations

import math
import sys

import jax
import jax.numpy as jnp

from bodiff_jax import machine, models, runs
from bodiff_jax.configs import recipes
from bodiff_jax.evaluation.published import PUBLISHED_SIZE
from experiments import common

NAME = "model_size"


# ---------------------------------------------------------------------------------------------
# Formulas (MACs of one forward on one window of W frames)


def _dit_macs(c, w: int) -> int:
    """DiT (bodiff_jax.models.dit): condition projection, input projection, timestep MLP,
    the shared adaLN modulation GEMM, depth x (qkv, scores, weighted sum, out proj, MLP), the
    optional final adaLN, output projection, per-joint output linear."""
    d, j = c.width, c.num_joints
    macs = w * j * c.cond_feats * 3  # ConditionProjection (B,W,3,18) x (3,J)
    macs += w * c.token_dim * d  # input_proj
    macs += c.time_freq_dim * d + d * d  # timestep MLP
    macs += d * c.depth * 6 * d  # adaLN modulations of every block (once a sample)
    per_block = w * d * 3 * d + 2 * w * w * d + w * d * d + 2 * w * d * c.mlp_hidden
    macs += c.depth * per_block
    if c.final_layer == "adaln":
        macs += d * 2 * d
    macs += w * d * c.token_dim  # output_proj
    macs += w * j * c.in_channels * c.out_channels  # feats_out
    return macs


def _avatarposer_macs(c, w: int) -> int:
    """AvatarPoser (bodiff_jax.models.avatarposer): embedding, layers x (qkv, scores,
    weighted sum, out proj, FFN), then the stabilizer and decoder heads on the last token
    ("last") or on every token ("sequence")."""
    d = c.embed
    macs = w * c.cond_dim * d
    macs += c.layers * (w * d * 3 * d + 2 * w * w * d + w * d * d + 2 * w * d * c.ffn)
    heads = (d * c.head_hidden + c.head_hidden * 6) + (d * c.head_hidden
                                                       + c.head_hidden * c.out_joints * 6)
    macs += heads * (w if c.predict == "sequence" else 1)
    return macs


def formula_macs(config, w: int) -> int | None:
    backbone = getattr(config, "backbone", None)
    if backbone == "dit":
        return _dit_macs(config, w)
    if backbone == "avatarposer":
        return _avatarposer_macs(config, w)
    return None


# ---------------------------------------------------------------------------------------------
# Counting in the jaxpr


def _sub_jaxprs(params):
    for value in params.values():
        items = value if isinstance(value, (tuple, list)) else (value,)
        for v in items:
            if isinstance(v, jax.extend.core.ClosedJaxpr):
                yield v.jaxpr
            elif isinstance(v, jax.extend.core.Jaxpr):
                yield v


def jaxpr_macs(jaxpr) -> int:
    """MACs of the dot_general and conv_general_dilated equations (recursing into calls;
    a scan body counts `length` times, a cond its most expensive branch)."""
    total = 0
    for eqn in jaxpr.eqns:
        name = eqn.primitive.name
        if name == "dot_general":
            (lc, rc), (lb, _) = eqn.params["dimension_numbers"]
            lhs, rhs = eqn.invars[0].aval.shape, eqn.invars[1].aval.shape
            batch = math.prod(lhs[i] for i in lb)
            contract = math.prod(lhs[i] for i in lc)
            lfree = math.prod(s for i, s in enumerate(lhs) if i not in lc and i not in lb)
            rb = eqn.params["dimension_numbers"][1][1]
            rfree = math.prod(s for i, s in enumerate(rhs) if i not in rc and i not in rb)
            total += batch * contract * lfree * rfree
        elif name == "conv_general_dilated":
            dn = eqn.params["dimension_numbers"]
            rhs = eqn.invars[1].aval.shape
            out = eqn.outvars[0].aval.shape
            rhs_spec = dn.rhs_spec  # (out feature dim, in feature dim, spatial dims...)
            k = math.prod(rhs[i] for i in rhs_spec[2:]) * rhs[rhs_spec[1]]
            total += math.prod(out) * k
        elif name == "cond":
            total += max(jaxpr_macs(b.jaxpr) for b in eqn.params["branches"])
        else:
            inner = sum(jaxpr_macs(j) for j in _sub_jaxprs(eqn.params))
            total += inner * (eqn.params.get("length", 1) if name == "scan" else 1)
    return total


# ---------------------------------------------------------------------------------------------


def _forward(config, w: int):
    """(pure fn(params, *inputs), abstract inputs) of one forward on a (1, W) window."""
    sparse = jax.ShapeDtypeStruct((1, w, 54), jnp.float32)
    if not models.is_denoiser(config):
        return (lambda p, s: models.regress(p, config, s)), (sparse,)
    x_t = jax.ShapeDtypeStruct((1, w, 22, 6), jnp.float32)
    t = jax.ShapeDtypeStruct((1,), jnp.int32)
    return (lambda p, x, tt, s: models.denoise(p, config, x, tt, s)), (x_t, t, sparse)


def measure(config, w: int) -> dict:
    shapes = jax.eval_shape(lambda k: models.init_params(k, config), jax.random.key(0))
    fn, inputs = _forward(config, w)
    n_params = models.count_params(shapes)
    compiled = jax.jit(fn).lower(shapes, *inputs).compile()
    cost = compiled.cost_analysis()
    if isinstance(cost, (list, tuple)):  # older JAX: one dict a device program
        cost = cost[0] if cost else {}
    flops = float(cost.get("flops", float("nan"))) if cost else float("nan")
    jaxpr = jax.make_jaxpr(fn)(shapes, *inputs)
    return {"params": n_params, "xla_flops": flops, "xla_gmacs": flops / 2e9,
            "jaxpr_gmacs": jaxpr_macs(jaxpr.jaxpr) / 1e9,
            "formula_gmacs": (None if formula_macs(config, w) is None
                              else formula_macs(config, w) / 1e9)}


def _models(args):
    from bodiff_jax.models import DiTConfig
    from bodiff_jax.models.avatarposer import AvatarPoserConfig

    if args.tiny_test:
        return [("BoDiffusion (tiny)", recipes.bodiffusion_model(tiny_test=True)),
                ("AvatarPoser (tiny)", recipes.avatarposer_model(tiny_test=True))]
    out = [("BoDiffusion (official DiT)", DiTConfig.official()),
           ("BoDiffusion (paper Fig. 2 DiT)", DiTConfig.paper())]
    try:
        from bodiff_jax.models.unet import UNetConfig

        out.append(("BoDiffusion-UNet", UNetConfig()))
    except ImportError:
        pass
    out += [("AvatarPoser", AvatarPoserConfig.single_frame()),
            ("AvatarPoser, predicting sequences", AvatarPoserConfig.sequence()),
            ("AvatarPoser-Large", AvatarPoserConfig.large()),
            ("BoDiffusion (CPU size)", recipes.bodiffusion_model(size="cpu")),
            ("AvatarPoser (CPU size)", recipes.avatarposer_model(size="cpu")),
            ("AvatarPoser-Large (CPU size)", recipes.avatarposer_model("large", size="cpu"))]
    return out


def main(argv: list[str] | None = None) -> int:
    machine.retain_freed_memory()  # as `bodiff` does, before JAX starts its threads
    parser = common.base_parser(NAME, __doc__)
    parser.add_argument("--window", type=int, default=41)
    args = parser.parse_args(argv)
    out = common.run_dir(args, NAME)
    rows, info = [], {}
    for label, config in _models(args):
        import dataclasses

        if config.window != args.window:
            config = dataclasses.replace(config, window=args.window)
        runs.say(f"[model_size] {label} ...", args)
        m = measure(config, args.window)
        info[label] = {**m, "config": config}
        rows.append([label, f"{m['params']:,}", f"{m['params'] / 1e6:.2f}",
                     f"{m['xla_gmacs']:.3f}", f"{m['jaxpr_gmacs']:.3f}",
                     runs.fmt(m["formula_gmacs"], 3), f"{2 * m['jaxpr_gmacs']:.3f}"])
    table = runs.simple_table(
        ["Model", "parameters", "M", "G MACs (XLA)", "G MACs (jaxpr)", "G MACs (formula)",
         "GFLOPs (2 x MACs)"], rows)
    published = runs.simple_table(
        ["Paper (A.4)", "parameters [M]", "\"GFLOPs\" (= G MACs)"],
        [[k, f"{v['params_m']:.2f}", f"{v['gmacs']:.2f}"] for k, v in PUBLISHED_SIZE.items()])
    sections = [
        f"One forward on one {args.window}-frame window, batch 1."
        + (" (TINY TEST: tiny models)" if args.tiny_test else "") + "\n",
        "## Ours\n", table,
        ("XLA's flops count element-wise work too (normalisations, activations, softmax) and "
         "halving them is only an approximation of MACs; the jaxpr column counts matmul and "
         "convolution multiply-accumulates exactly.\n"),
        "## Published\n", published,
    ]
    common.write_table(out, title="Model size (paper A.4)", sections=sections,
                       results={"window": args.window, "models": info,
                                "published": PUBLISHED_SIZE, "machine": runs.machine_info(),
                                "tiny_test": bool(args.tiny_test)})
    return 0


if __name__ == "__main__":
    sys.exit(main())
