"""The DiT's hand-made gradient paths must be the same function with the same gradient as
plain autodiff: the block stack (an unrolled loop when evaluated, a scan when differentiated:
models/dit.py `run_blocks`), the LayerNorm + adaLN modulation with its written backward
(models/layers.py `norm_modulate`) and the token embedding / output projection, folded when
differentiated (models/dit.py `embed_tokens`, `project_out`)."""

import jax
import jax.numpy as jnp
import numpy as np

from bodiff_jax.models import DiTConfig, denoise, dit, init_params
from bodiff_jax.models.layers import layer_norm, modulate, norm_modulate


def _inputs(cfg, b=3, seed=0):
    rng = np.random.default_rng(seed)
    x_t = jnp.asarray(rng.normal(size=(b, cfg.window, cfg.num_joints, cfg.feats)), jnp.float32)
    sparse = jnp.asarray(rng.normal(size=(b, cfg.window, cfg.cond_dim)), jnp.float32)
    t = jnp.asarray(rng.integers(0, 1000, size=(b,)), jnp.int32)
    return x_t, t, sparse


def test_scanned_gradient_equals_unrolled_gradient():
    cfg = DiTConfig(width=32, depth=3, heads=4, window=9)
    params = init_params(jax.random.key(0), cfg)
    x_t, t, sparse = _inputs(cfg)
    weights = jnp.asarray(np.random.default_rng(1).normal(size=(3, 9, 22, 12)), jnp.float32)

    def loss(p, run_blocks):
        orig, orig_depth = dit.run_blocks, dit.SCAN_MIN_DEPTH
        dit.run_blocks, dit.SCAN_MIN_DEPTH = run_blocks, 1  # depth 3: through run_blocks
        try:
            return jnp.sum(weights * denoise(p, cfg, x_t, t, sparse))
        finally:
            dit.run_blocks, dit.SCAN_MIN_DEPTH = orig, orig_depth

    unrolled = jax.jit(jax.value_and_grad(lambda p: loss(p, dit._blocks_unrolled)))
    scanned = jax.jit(jax.value_and_grad(lambda p: loss(p, dit.run_blocks)))
    (v0, g0), (v1, g1) = unrolled(params), scanned(params)
    np.testing.assert_allclose(float(v1), float(v0), rtol=1e-5)
    flat0, flat1 = jax.tree.leaves_with_path(g0), jax.tree.leaves(g1)
    assert len(flat0) == len(flat1)
    for (path, a), b in zip(flat0, flat1, strict=True):
        scale = float(jnp.max(jnp.abs(a))) + 1e-12
        assert float(jnp.max(jnp.abs(a - b))) <= 1e-4 * scale, jax.tree_util.keystr(path)
    # every block's weights receive a gradient (the scan's stacked cotangent is split back)
    assert float(jnp.abs(g1["blocks"]["2"]["mlp"]["fc2"]["kernel"]).sum()) > 0


def test_forward_equals_scanned_forward(monkeypatch):
    monkeypatch.setattr(dit, "SCAN_MIN_DEPTH", 1)  # depth 2 through run_blocks
    cfg = DiTConfig(width=32, depth=2, heads=2, window=7)
    params = init_params(jax.random.key(1), cfg)
    x_t, t, sparse = _inputs(cfg, b=2, seed=3)
    out = denoise(params, cfg, x_t, t, sparse)
    # the differentiated path's primal output (the scan) equals the plain forward
    out_vjp, _ = jax.vjp(lambda p: denoise(p, cfg, x_t, t, sparse), params)
    np.testing.assert_allclose(np.asarray(out_vjp), np.asarray(out), rtol=1e-5, atol=1e-6)


def test_shallow_stack_is_not_scanned(monkeypatch):
    """Below SCAN_MIN_DEPTH the gradient program has no loop; from it on it has one."""
    cfg = DiTConfig(width=16, depth=2, heads=2, window=5)
    params = init_params(jax.random.key(2), cfg)
    x_t, t, sparse = _inputs(cfg, b=1, seed=4)

    def hlo(min_depth):
        monkeypatch.setattr(dit, "SCAN_MIN_DEPTH", min_depth)
        f = jax.grad(lambda p: jnp.sum(denoise(p, cfg, x_t, t, sparse)))
        return jax.jit(f).lower(params).as_text()

    assert "while" not in hlo(3)
    assert "while" in hlo(2)


def _plain_norm_modulate(x, shift, scale, eps=1e-6):
    return modulate(layer_norm(x, eps), shift, scale)


def test_norm_modulate_value_and_vjp_equal_autodiff():
    """Per-sample (B, 1, D) and shared (1, 1, D) modulations; one row is constant (variance
    0: only eps keeps the rstd finite) and one has a large offset."""
    rng = np.random.default_rng(0)
    x = rng.normal(size=(3, 5, 16)) * 2.0 + 0.5
    x[0, 0] = 1.25  # constant row
    x[1, 2] += 300.0  # large mean
    x = jnp.asarray(x, jnp.float32)
    cot = jnp.asarray(rng.normal(size=x.shape), jnp.float32)
    for shape in ((3, 1, 16), (1, 1, 16)):
        shift = jnp.asarray(rng.normal(size=shape), jnp.float32)
        scale = jnp.asarray(rng.normal(size=shape), jnp.float32)
        out, vjp = jax.vjp(norm_modulate, x, shift, scale)
        ref, ref_vjp = jax.vjp(_plain_norm_modulate, x, shift, scale)
        np.testing.assert_allclose(out, ref, rtol=1e-6, atol=1e-6)
        for got, want, name in zip(vjp(cot), ref_vjp(cot), ("x", "shift", "scale"), strict=True):
            assert got.shape == want.shape, name
            assert bool(jnp.all(jnp.isfinite(got))), name
            np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4, err_msg=name)
    # the constant row's input gradient is finite and orthogonal to a shift of the row
    g = vjp(cot)[0][0, 0]
    assert abs(float(jnp.sum(g))) < 1e-3


def _rand(rng, *shape, dtype=jnp.float32):
    return jnp.asarray(rng.normal(size=shape), jnp.float32).astype(dtype)


def _check_vjp(fn, args, names, *, rtol):
    """fn's value and every cotangent against plain autodiff of its primal (fn.fun)."""
    out, vjp = jax.vjp(fn, *args)
    ref, ref_vjp = jax.vjp(fn.fun, *args)
    np.testing.assert_allclose(np.asarray(out, np.float32), np.asarray(ref, np.float32),
                               rtol=rtol, atol=rtol)
    cot = _rand(np.random.default_rng(9), *out.shape)
    for got, want, arg, name in zip(vjp(cot), ref_vjp(cot), args, names, strict=True):
        assert got.shape == arg.shape and got.dtype == arg.dtype, name
        scale = float(jnp.max(jnp.abs(want.astype(jnp.float32)))) + 1e-12
        np.testing.assert_allclose(np.asarray(got, np.float32) / scale,
                                   np.asarray(want, np.float32) / scale, atol=rtol, err_msg=name)


def test_embed_tokens_folded_vjp_equals_autodiff_of_the_layers():
    """cond_proj + concat + input_proj, folded under differentiation: the same value and the
    same five cotangents (nonzero bias; 4 joints, 3 x-channels, 3 groups of 5 features);
    with bfloat16 kernels (mixed-precision training) each cotangent keeps its input's dtype."""
    rng = np.random.default_rng(0)
    b, w, j, f, g, c, d = 2, 5, 4, 3, 3, 5, 16
    for dtype, rtol in ((jnp.float32, 1e-5), (jnp.bfloat16, 2e-2)):
        args = (_rand(rng, b, w, j, f), _rand(rng, b, w, g, c), _rand(rng, g, j, dtype=dtype),
                _rand(rng, j * (f + c), d, dtype=dtype), _rand(rng, d))
        _check_vjp(dit.embed_tokens, args, ("x_t", "groups", "cond_kernel", "in_kernel",
                                            "in_bias"), rtol=rtol)
    # the evaluated value is the official layers' (token layout j * 24 + c, x_t first)
    x_t, groups, k, w_in, b_in = (a.astype(jnp.float32) for a in args)
    cond = np.einsum("bwgf,gj->bwjf", np.asarray(groups), np.asarray(k))
    tokens = np.concatenate([np.asarray(x_t), cond], -1).reshape(b, w, -1)
    np.testing.assert_allclose(dit.embed_tokens(x_t, groups, k, w_in, b_in),
                               tokens @ np.asarray(w_in) + np.asarray(b_in), rtol=1e-5, atol=1e-5)


def test_project_out_folded_vjp_equals_autodiff_of_the_layers():
    rng = np.random.default_rng(1)
    b, w, d, j, c, e = 2, 5, 16, 4, 7, 6
    for dtype, rtol in ((jnp.float32, 1e-5), (jnp.bfloat16, 2e-2)):
        args = (_rand(rng, b, w, d), _rand(rng, d, j * c, dtype=dtype), _rand(rng, j * c),
                _rand(rng, c, e, dtype=dtype), _rand(rng, e))
        _check_vjp(dit.project_out, args, ("h", "out_kernel", "out_bias", "feats_kernel",
                                           "feats_bias"), rtol=rtol)
    h, w_out, b_out, w_f, b_f = (np.asarray(a, np.float32) for a in args)
    want = ((h @ w_out + b_out).reshape(b, w, j, c) @ w_f) + b_f
    np.testing.assert_allclose(dit.project_out(*args[:1], *(jnp.asarray(a) for a in
                               (w_out, b_out, w_f, b_f))), want, rtol=1e-5, atol=1e-5)


def test_dit_gradient_with_written_vjps_equals_plain_autodiff(monkeypatch):
    """The whole denoiser's gradient (final adaLN layer included) is unchanged by the
    written LayerNorm backward and the folded input / output projections."""
    cfg = DiTConfig(width=32, depth=2, heads=4, window=9, final_layer="adaln")
    params = init_params(jax.random.key(1), cfg)
    x_t, t, sparse = _inputs(cfg, seed=2)
    weights = jnp.asarray(np.random.default_rng(3).normal(size=(3, 9, 22, 12)), jnp.float32)

    def loss(p):
        return jnp.sum(weights * denoise(p, cfg, x_t, t, sparse))

    v1, g1 = jax.jit(jax.value_and_grad(loss))(params)
    monkeypatch.setattr(dit, "norm_modulate", _plain_norm_modulate)
    monkeypatch.setattr(dit, "embed_tokens", dit.embed_tokens.fun)
    monkeypatch.setattr(dit, "project_out", dit.project_out.fun)
    v0, g0 = jax.jit(jax.value_and_grad(loss))(params)
    # the folded forward re-associates sums: rounding relative to the summed magnitudes
    magnitude = float(jnp.sum(jnp.abs(weights * denoise(params, cfg, x_t, t, sparse))))
    np.testing.assert_allclose(float(v1), float(v0), rtol=0, atol=1e-6 * magnitude)
    for (path, a), b in zip(jax.tree.leaves_with_path(g0), jax.tree.leaves(g1), strict=True):
        scale = float(jnp.max(jnp.abs(a))) + 1e-12
        np.testing.assert_allclose(np.asarray(b) / scale, np.asarray(a) / scale, atol=2e-5,
                                   err_msg=jax.tree_util.keystr(path))


FLOAT64_SCRIPT = r"""
import json
import jax
jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import numpy as np
from bodiff_jax.models import DiTConfig, denoise, dit, init_params
from bodiff_jax.models.layers import layer_norm, modulate, norm_modulate

rng = np.random.default_rng(0)
r = lambda *s: jnp.asarray(rng.normal(size=s), jnp.float64)
out = {}

def rel(a, b):
    return float(jnp.max(jnp.abs(a - b)) / (jnp.max(jnp.abs(b)) + 1e-300))

def check(name, fn, ref, args):
    y, vjp = jax.vjp(fn, *args)
    y0, vjp0 = jax.vjp(ref, *args)
    cot = r(*y.shape)
    grads = [(g.dtype.name, rel(g, h)) for g, h in zip(vjp(cot), vjp0(cot))]
    out[name] = {"dtype": y.dtype.name, "value": rel(y, y0), "grads": grads}

plain_nm = lambda x, s, c, eps=1e-6: modulate(layer_norm(x, eps), s, c)
check("norm_modulate", norm_modulate, plain_nm, (r(3, 5, 16), r(3, 1, 16), r(1, 1, 16)))
check("embed_tokens", dit.embed_tokens, dit.embed_tokens.fun,
      (r(2, 5, 4, 3), r(2, 5, 3, 5), r(3, 4), r(4 * 8, 16), r(16)))
check("project_out", dit.project_out, dit.project_out.fun,
      (r(2, 5, 16), r(16, 4 * 7), r(4 * 7), r(7, 6), r(6)))

cfg = DiTConfig(width=32, depth=2, heads=4, window=9, final_layer="adaln")
params = jax.tree.map(lambda a: a.astype(jnp.float64), init_params(jax.random.key(1), cfg))
x_t, sparse, wts = r(3, 9, 22, 6), r(3, 9, 54), r(3, 9, 22, 12)
t = jnp.asarray([5, 500, 999])
loss = lambda p: jnp.sum(wts * denoise(p, cfg, x_t, t, sparse))
dit.SCAN_MIN_DEPTH = 1  # the block stack through run_blocks' written VJP as well
v1, g1 = jax.value_and_grad(loss)(params)
dit.SCAN_MIN_DEPTH = 10**9
dit.norm_modulate, dit.embed_tokens = plain_nm, dit.embed_tokens.fun
dit.project_out = dit.project_out.fun
v0, g0 = jax.value_and_grad(loss)(params)
out["dit"] = {"dtype": sorted({g.dtype.name for g in jax.tree.leaves(g1)}),
              "value": float(abs(v1 - v0) / abs(v0)),
              "grads": max(rel(b, a) for a, b in zip(jax.tree.leaves(g0), jax.tree.leaves(g1)))}
print("RESULT" + json.dumps(out))
"""


def test_written_vjps_are_exact_in_float64():
    """With float64 inputs every written backward (norm_modulate, embed_tokens, project_out,
    run_blocks) computes in float64: its cotangents and the whole DiT's parameter gradients
    equal plain autodiff's to 1e-10 relative (a float32 step anywhere would leave ~1e-7; the
    written and autodiff formulas only differ in float64 summation order, ~1e-15)."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    repo = Path(__file__).resolve().parents[1]
    proc = subprocess.run([sys.executable, "-c", FLOAT64_SCRIPT], cwd=repo, capture_output=True,
                          text=True, timeout=300, check=False)
    assert proc.returncode == 0, proc.stderr[-4000:]
    res = json.loads(next(ln for ln in proc.stdout.splitlines()
                          if ln.startswith("RESULT")).removeprefix("RESULT"))
    for name in ("norm_modulate", "embed_tokens", "project_out"):
        assert res[name]["dtype"] == "float64" and res[name]["value"] < 1e-10, name
        for dtype, err in res[name]["grads"]:
            assert dtype == "float64" and err < 1e-10, (name, res[name]["grads"])
    assert res["dit"]["dtype"] == ["float64"]
    assert res["dit"]["value"] < 1e-10 and res["dit"]["grads"] < 1e-10, res["dit"]
