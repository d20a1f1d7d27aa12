"""Training-mode BatchNorm + ReLU6 with a hand-written gradient (issue #7).

What it replaces: `relu6(nnx.BatchNorm(x))` with batch statistics, differentiated by JAX. On an
H100 the train step's reductions (which we read as BatchNorm's, forward and backward) took 4.46 ms
of 11.9 ms of kernel time at batch 128 (docs/BENCHMARKS.md run 5), more than the convolutions.
Autodiff through mean/var produces one reduction per statistic and per use, and keeps the
float32 normalised activations alive for the backward pass.

This version computes the same function with the textbook BatchNorm gradient:

  forward   mean, E[x^2] in one pass over x (flax's `use_fast_variance` formula, var clipped at
            0), out = clip(xhat * scale + bias, 0, 6) with xhat = (x - mean) * rsqrt(var + eps)
  backward  dz = g * (0 < z < 6); dbias = sum(dz); dscale = sum(dz * xhat) in one pass over
            (g, x); dx = scale * rstd / m * (m * dz - dbias - xhat * dscale) in a second
            elementwise pass. Only x (in its own dtype) and per-channel vectors are saved:
            xhat and z are recomputed, inside the fusions that need them.

The batch mean and variance are returned for the running-average update and are not
differentiable (their cotangents are ignored; flax also stops their gradient). Results match
flax's BatchNorm + ReLU6 to float rounding (tests/test_models.py): parameters, checkpoints and
the ONNX export do not change. Inference (running averages) keeps flax's path.
RECON_BATCHNORM=flax|fused|fuseddot|pallas picks it; "auto" is "pallas" for bfloat16 on a
single GPU and "flax" everywhere else (docs/BENCHMARKS.md run 15: pallas 1.33x flax and 1.17x
fused in the bf16 train step at batch 512 on an H100; fused alone was slower than flax in the
step, runs 6 and 12). Why not on several devices: the train step is data-parallel by shardings
alone (train_state.py), and XLA's partitioner cannot split a Pallas custom call, so it would
gather the activations onto every device; a shard_map of the sums with a psum is the way there,
not built. Why not float32: not measured. The CPU runs Pallas only in its interpreter.
"pallas" is "fused" with the per-channel sums of the forward (sum x, sum x^2) and of the
backward (sum dz, sum dz * xhat, with dz's ReLU6 mask computed in the kernel) as Pallas kernels
(pallas_bn.py). "fuseddot" is "fused" with every per-channel sum
(mean, E[x^2], dbias, dscale) a matmul with a ones vector, [1, P] @ [P, C] accumulated in
float32. Why try it: on the H100 the step's reductions moved their bytes at a fraction of the
copy bandwidth (run 5), and a GEMV over P rows is a shape cuBLAS and XLA's Triton GEMM fusions
(which take elementwise producers into the GEMM) run near the memory bandwidth. Same values up
to summation order.
"""

from __future__ import annotations

import functools
import os

import jax
import jax.numpy as jnp

from recon_jax.models import pallas_bn


def single_gpu() -> bool:
    """Whether the step runs on one GPU: where the Pallas kernels are defaults (XLA's
    partitioner cannot split a Pallas call across devices)."""
    return jax.default_backend() == "gpu" and jax.device_count() == 1


def batchnorm_mode(dtype=jnp.float32) -> str:
    """ "flax" | "fused" | "fuseddot" | "pallas": RECON_BATCHNORM, else ("auto") pallas for a
    bfloat16 compute dtype on a single GPU, flax otherwise (module doc)."""
    choice = os.environ.get("RECON_BATCHNORM", "auto")
    if choice == "auto":
        return "pallas" if single_gpu() and jnp.dtype(dtype) == jnp.bfloat16 else "flax"
    if choice not in ("flax", "fused", "fuseddot", "pallas"):
        raise ValueError(
            f"RECON_BATCHNORM must be auto, flax, fused, fuseddot or pallas, not {choice!r}"
        )
    return choice


def _axes(x):
    return tuple(range(x.ndim - 1))  # NHWC (or [B, C]): statistics over all but channels


def _channel_sums(by_dot, *terms):
    """Per-channel sums over all axes but the last of each term [..., C], in float32: by jnp.sum
    or (by_dot) as one ones-vector matmul over the terms side by side ([P, k C])."""
    if not by_dot:
        return [jnp.sum(t.astype(jnp.float32), _axes(t)) for t in terms]
    c = terms[0].shape[-1]
    rows = jnp.concatenate([t.reshape(-1, c).astype(jnp.float32) for t in terms], axis=-1)
    ones = jnp.ones((rows.shape[0],), jnp.float32)
    # HIGHEST: no TF32 rounding of the summands (a GEMV is bound by memory, not arithmetic).
    sums = jnp.dot(ones, rows, precision=jax.lax.Precision.HIGHEST)
    return [sums[i * c : (i + 1) * c] for i in range(len(terms))]


def _stats(x, sums="jnp"):
    x32 = x.astype(jnp.float32)
    count = x.size // x.shape[-1]
    if sums == "pallas":
        total, total_sq = pallas_bn.channel_stats(x)
    else:
        total, total_sq = _channel_sums(sums == "dot", x32, jnp.square(x32))
    mean, mean_sq = total / count, total_sq / count
    return mean, jnp.maximum(0.0, mean_sq - jnp.square(mean))


def normalize_relu6(x, mean, rstd, scale, bias):
    """relu6((x - mean) * rstd * scale + bias) in float32, in x's dtype (the statistics and
    parameters as given, float32 in the model)."""
    z = (x.astype(jnp.float32) - mean) * (rstd * scale.astype(jnp.float32)) + bias.astype(
        jnp.float32
    )
    return jnp.clip(z, 0.0, 6.0).astype(x.dtype)


def _forward(x, scale, bias, epsilon, sums="jnp"):
    mean, var = _stats(x, sums)
    rstd = jax.lax.rsqrt(var + epsilon)
    return normalize_relu6(x, mean, rstd, scale, bias), mean, var, rstd


@functools.partial(jax.custom_vjp, nondiff_argnums=(4,))
def _bn_relu6(x, scale, bias, epsilon, sums):
    out, mean, var, _ = _forward(x, scale, bias, epsilon, sums)
    return out, mean, var


def _bn_relu6_fwd(x, scale, bias, epsilon, sums):
    out, mean, var, rstd = _forward(x, scale, bias, epsilon, sums)
    return (out, mean, var), (x, mean, rstd, scale, bias, epsilon)


def _bn_relu6_bwd(sums, res, cotangents):
    x, mean, rstd, scale, bias, epsilon = res
    g = cotangents[0].astype(jnp.float32)  # mean/var cotangents: not differentiable (doc)
    count = x.size // x.shape[-1]
    scale32 = scale.astype(jnp.float32)
    xhat = (x.astype(jnp.float32) - mean) * rstd
    z = xhat * scale32 + bias.astype(jnp.float32)
    dz = jnp.where((z > 0.0) & (z < 6.0), g, 0.0)
    if sums == "pallas":  # the kernel recomputes xhat and the mask from (g, x) in one read
        dbias, dscale = pallas_bn.channel_grad_sums(cotangents[0], x, mean, rstd, scale, bias)
    else:
        dbias, dscale = _channel_sums(sums == "dot", dz, dz * xhat)
    dx = (scale32 * rstd / count) * (count * dz - dbias - xhat * dscale)
    return (
        dx.astype(x.dtype),
        dscale.astype(scale.dtype),
        dbias.astype(bias.dtype),
        jnp.zeros_like(epsilon),
    )


_bn_relu6.defvjp(_bn_relu6_fwd, _bn_relu6_bwd)


def bn_relu6_grad(sums, residuals, g):
    """(dx, dscale, dbias, depsilon) of batchnorm_relu6 for the cotangent g of its output, its
    path through the batch statistics included. residuals: (x, mean, rstd, scale, bias,
    epsilon); sums: "jnp" | "dot" | "pallas" (sums_mode)."""
    return _bn_relu6_bwd(sums, residuals, (g, None, None))


def sums_mode(dtype) -> str:
    """How the fused forms sum per channel at this compute dtype: "dot" (fuseddot), "pallas"
    or "jnp" (fused; flax's counts as fused where a caller asks)."""
    return {"fuseddot": "dot", "pallas": "pallas"}.get(batchnorm_mode(dtype), "jnp")


def batch_stats(x, sums: str = "jnp"):
    """(mean, biased variance) float32 [C] of x over all axes but the last, as the fused
    forward computes them (flax's fast-variance formula, clipped at 0)."""
    return _stats(x, sums)


@functools.partial(jax.custom_vjp, nondiff_argnums=(6,))
def _bn_relu6_given(x, mean, var, scale, bias, epsilon, sums):
    return normalize_relu6(x, mean, jax.lax.rsqrt(var + epsilon), scale, bias)


def _bn_relu6_given_fwd(x, mean, var, scale, bias, epsilon, sums):
    out = _bn_relu6_given(x, mean, var, scale, bias, epsilon, sums)
    return out, (x, mean, jax.lax.rsqrt(var + epsilon), scale, bias, epsilon)


def _bn_relu6_given_bwd(sums, res, g):
    # The full BatchNorm gradient (its path through the batch mean and variance included), so
    # mean and var, computed from x by the caller, get no cotangent of their own.
    dx, dscale, dbias, depsilon = _bn_relu6_bwd(sums, res, (g, None, None))
    mean = res[1]
    return dx, jnp.zeros_like(mean), jnp.zeros_like(mean), dscale, dbias, depsilon


_bn_relu6_given.defvjp(_bn_relu6_given_fwd, _bn_relu6_given_bwd)


def batchnorm_relu6_from_sums(x, total, total_sq, scale, bias, epsilon: float = 1e-5):
    """batchnorm_relu6 with the batch's per-channel sum(x) and sum(x^2) (float32 [C]) already
    computed, e.g. by the convolution that wrote x (pallas_depthwise.pallas_depthwise_forward),
    so the statistics pass over x is skipped; the backward sums as batchnorm_mode says (flax's
    counts as fused here). Same returns."""
    sums = sums_mode(x.dtype)
    count = x.size // x.shape[-1]
    mean = jax.lax.stop_gradient(total) / count
    var = jnp.maximum(0.0, jax.lax.stop_gradient(total_sq) / count - jnp.square(mean))
    out = _bn_relu6_given(x, mean, var, scale, bias, jnp.asarray(epsilon, jnp.float32), sums)
    return out, mean, var


def batchnorm_relu6(x, scale, bias, epsilon: float = 1e-5):
    """relu6(batch_norm(x)) with batch statistics over all axes but the last.

    x: [..., C] any float dtype; scale, bias: [C]. Returns (out [..., C] in x's dtype, batch
    mean [C] float32, biased batch variance [C] float32); the statistics carry no gradient."""
    sums = sums_mode(x.dtype)
    out, mean, var = _bn_relu6(x, scale, bias, jnp.asarray(epsilon, jnp.float32), sums)
    return out, jax.lax.stop_gradient(mean), jax.lax.stop_gradient(var)
