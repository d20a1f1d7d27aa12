"""BatchNorm + ReLU6 folded into the read of the depthwise conv after it (issue #7).

Why: in the bf16 train step on an H100 (docs/BENCHMARKS.md run 21) XLA's elementwise fusions
took 15.2 of 51.4 ms of kernel time at batch 1,024, and each layer's BatchNorm apply is one of
them: it reads the conv's output x and writes z = relu6(batchnorm(x)) for the next conv to read
again. XLA cannot fuse an elementwise producer into a Pallas call, and its GEMM-fusion flags do
not fold it into the pointwise GEMMs either (run 22). Before each Pallas depthwise layer
("pallas" mode) that write and read are ours to remove: the kernel loads x and normalises each
tap as it reads it (pallas_depthwise.fold_input), so z is never written. That is 13 layers a
MobileNet (the stem's and the 12 pointwise outputs that feed a depthwise layer), about 1.2M
elements a sample each way at 160x120 per MobileNet.

  bn_relu6_depthwise(x, mean, var, scale, bias, eps, kernel, stride)
      = pallas_depthwise_with_sums(relu6(batchnorm(x)), kernel, stride), the BatchNorm with the
        batch statistics mean, var of x (computed by the caller, who also updates the running
        averages), z rounded to x's dtype exactly as fused_bn.normalize_relu6 rounds it.

Backward, from the cotangent dy of y (the sums carry none, as in pallas_depthwise_with_sums):
the input gradient dz of the conv (the same Pallas kernel at stride 1, cuDNN's at stride 2; it
needs no z), the weight gradient by the Pallas kernel reading x with the same fold (no z
either), and the full BatchNorm + ReLU6 gradient from (dz, x) as fused_bn computes it (its path
through the batch statistics included, so mean and var get no cotangent). Residuals: x and
per-channel vectors, as before (z was the residual of the conv; x that of BatchNorm): the fold
also keeps one activation-sized tensor a layer fewer alive for the backward pass.

RECON_BN_FOLD=1 turns it on where it applies (MobileNetV1: a conv whose training-mode
BatchNorm runs fused or pallas, followed by a depthwise layer in "pallas" mode whose tiles fit);
0, the default, keeps the unfolded layers. Same values either way to float rounding
(tests/test_models.py): parameters, checkpoints and the export do not change.

Measured (docs/BENCHMARKS.md run 24, one H100, bf16 step, paper config): the fold is SLOWER,
0.67x at batch 512, 1,024 and 2,048 (13,374 against 20,045 samples/s at 1,024). XLA's
elementwise fusions fell by the 3.3 ms a step estimated above (15.22 -> 11.92 ms), but the
Pallas kernels rose from 21.5 to 50.4 ms: each input element is read by 9 taps, so the fold's
arithmetic (and above all the round trip through bfloat16 that keeps the unfolded values) runs
9 times per element in kernels that were bound by their loads. Without the rounding (one FMA
and the clip per tap, an experiment not kept) the kernels took 30.8 ms and the step 0.85x.
Where the fold pays is memory: the step's temporaries fall by 29% (15.6 -> 11.0 GiB at batch
1,024, 31.1 -> 22.1 GiB at 2,048), since z is no longer kept for the backward pass. A fold
that normalises each input element once (a staged row in shared memory, which Pallas's Triton
backend does not give) is what would make it faster; not written.
"""

from __future__ import annotations

import functools
import os

import jax
import jax.numpy as jnp

from recon_jax.models import fused_bn, pallas_depthwise
from recon_jax.models.depthwise import pallas_input_grad


def fold_enabled() -> bool:
    """RECON_BN_FOLD: "1" folds BatchNorm + ReLU6 into the next Pallas depthwise read."""
    choice = os.environ.get("RECON_BN_FOLD", "0")
    if choice not in ("0", "1"):
        raise ValueError(f"RECON_BN_FOLD must be 0 or 1, not {choice!r}")
    return choice == "1"


def _affine(mean, rstd, scale, bias):
    """(mean, a, bias) of pallas_depthwise.fold_input, float32 [C]: a = rstd * scale, the
    factor fused_bn.normalize_relu6 multiplies by."""
    return mean, rstd * scale.astype(jnp.float32), bias.astype(jnp.float32)


@functools.partial(jax.custom_vjp, nondiff_argnums=(7, 8))
def bn_relu6_depthwise(x, mean, var, scale, bias, epsilon, kernel, stride: int, sums: str):
    """(y, sum(y), sum(y^2)) of the SAME depthwise conv (kernel [kh, kw, 1, C], in x's dtype)
    of relu6(batchnorm(x)) with batch statistics mean, var (float32 [C], from x; module doc).
    sums: how the BatchNorm backward sums ("pallas" or "jnp", as fused_bn). Needs
    pallas_depthwise.blocks(Wo, C) and a square stride."""
    return _folded_forward(x, mean, jax.lax.rsqrt(var + epsilon), scale, bias, kernel, stride)


def _folded_forward(x, mean, rstd, scale, bias, kernel, stride):
    affine = _affine(mean, rstd, scale, bias)
    return pallas_depthwise.pallas_depthwise_forward(
        x, kernel.astype(x.dtype), stride, affine=affine
    )


def _fold_fwd(x, mean, var, scale, bias, epsilon, kernel, stride, sums):
    rstd = jax.lax.rsqrt(var + epsilon)
    out = _folded_forward(x, mean, rstd, scale, bias, kernel, stride)
    return out, (x, mean, rstd, scale, bias, epsilon, kernel)


def _fold_bwd(stride, sums, residuals, cotangents):
    x, mean, rstd, scale, bias, epsilon, kernel = residuals
    dy = cotangents[0].astype(x.dtype)
    dz = pallas_input_grad(x, kernel, dy, stride)  # x (not z) gives its shape and dtype only
    affine = _affine(mean, rstd, scale, bias)
    dk = pallas_depthwise.pallas_weight_grad(x, dy, kernel.shape[:2], stride, affine=affine)
    dx, dscale, dbias, depsilon = fused_bn.bn_relu6_grad(
        sums, (x, mean, rstd, scale, bias, epsilon), dz
    )
    zeros = jnp.zeros_like(mean)
    return dx, zeros, zeros, dscale, dbias, depsilon, dk.astype(kernel.dtype)


bn_relu6_depthwise.defvjp(_fold_fwd, _fold_bwd)


def batch_statistics(x, sums: str):
    """(mean, biased var) float32 [C] of x over all axes but channels, without gradient (the
    fold's backward carries BatchNorm's full gradient): fused_bn's formula and sums."""
    # Stopped at x: a Pallas call has no derivative rules, and none is wanted here.
    return fused_bn.batch_stats(jax.lax.stop_gradient(x), sums)
