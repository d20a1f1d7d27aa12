"""PyTorch reference of RECON's latent goal model and Eq. 2 loss, for side-by-side benchmarks.

Written the way a strong PyTorch user would: channels_last, torch.compile of the whole train
step, fused Adam, bf16 autocast. Same architecture as recon_jax.models.goal_model (MobileNet v1
with BatchNorm + ReLU6 for both encoder (6-channel stacked frames) and decoder (o_t), 64-d latent,
3-d Gaussian head over (linear, angular, distance)). Used by experiments/bench_train.py --torch.
Not part of the installed package: PyTorch is not a project dependency.
"""

from __future__ import annotations

import math
import time

import torch
from torch import nn

from recon_jax.models.mobilenet import MOBILENET_V1_BLOCKS, scaled

# The same block table and channel rounding as the JAX model, so both benchmark one architecture.
BLOCKS = MOBILENET_V1_BLOCKS
_scaled = scaled


def _conv_bn(cin, cout, k, s, groups=1):
    return nn.Sequential(
        nn.Conv2d(cin, cout, k, s, padding=k // 2, groups=groups, bias=False),
        nn.BatchNorm2d(cout, eps=1e-5, momentum=0.1),
        nn.ReLU6(inplace=True),
    )


class MobileNetV1(nn.Module):
    def __init__(self, cin, width=1.0):
        super().__init__()
        c = _scaled(32, width)
        layers = [_conv_bn(cin, c, 3, 2)]
        for cout_full, s in BLOCKS:
            cout = _scaled(cout_full, width)
            layers += [_conv_bn(c, c, 3, s, groups=c), _conv_bn(c, cout, 1, 1)]
            c = cout
        self.body = nn.Sequential(*layers)
        self.features = c

    def forward(self, x):
        return self.body(x).mean(dim=(2, 3))


class LatentGoalModel(nn.Module):
    def __init__(self, width=1.0, latent_dim=64):
        super().__init__()
        self.enc = MobileNetV1(6, width)
        self.enc_head = nn.Linear(self.enc.features, 2 * latent_dim)
        self.dec = MobileNetV1(3, width)
        self.dec_head = nn.Linear(self.dec.features + latent_dim, 6)

    def forward(self, obs, goal, noise):
        h = self.enc_head(self.enc(torch.cat([obs, goal], dim=1)))
        mean, log_std = h.float().chunk(2, dim=-1)
        log_std = log_std.clamp(-7.0, 3.0)
        z = mean + log_std.exp() * noise
        out = self.dec_head(torch.cat([self.dec(obs), z.to(obs.dtype)], dim=-1)).float()
        dmean, dlog_std = out.chunk(2, dim=-1)
        return mean, log_std, dmean, dlog_std.clamp(-7.0, 3.0)


def recon_loss(model, obs, goal, y, noise, beta=1.0):
    mean, log_std, dmean, dlog_std = model(obs, goal, noise)
    zz = (y - dmean) * torch.exp(-dlog_std)
    nll = (0.5 * zz * zz + dlog_std + 0.5 * math.log(2 * math.pi)).sum(-1)
    kl = 0.5 * (mean * mean + torch.exp(2 * log_std) - 1.0 - 2 * log_std).sum(-1)
    return (nll + beta * kl).mean()


def benchmark(
    batch, height, width_px, width=1.0, bf16=True, steps=20, warmup=5, device="cuda", mode=None
):
    """Samples/s of the compiled train step on random data already on the device.

    mode: torch.compile mode; "reduce-overhead" replays the step as a CUDA graph, which removes
    the per-kernel launch cost that bounds a small-batch step of ~60 conv layers."""
    torch.backends.cudnn.benchmark = True
    torch.backends.cuda.matmul.allow_tf32 = True
    torch.backends.cudnn.allow_tf32 = True
    model = LatentGoalModel(width).to(device).to(memory_format=torch.channels_last)
    opt = torch.optim.Adam(model.parameters(), lr=1e-4, fused=(device == "cuda"))

    def to_images(n):
        x = torch.randint(0, 256, (n, 3, height, width_px), device=device, dtype=torch.uint8)
        return x

    obs_u8, goal_u8 = to_images(batch), to_images(batch)
    y = torch.randn(batch, 3, device=device)

    def step(obs_u8, goal_u8, y):
        obs = (obs_u8.float() / 127.5 - 1.0).contiguous(memory_format=torch.channels_last)
        goal = (goal_u8.float() / 127.5 - 1.0).contiguous(memory_format=torch.channels_last)
        noise = torch.randn(batch, 64, device=device)
        with torch.autocast(device_type="cuda", dtype=torch.bfloat16, enabled=bf16):
            loss = recon_loss(model, obs, goal, y, noise)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        return loss

    step = torch.compile(step, mode=mode)
    mark = getattr(getattr(torch, "compiler", None), "cudagraph_mark_step_begin", None)

    def run():
        if mark is not None and mode == "reduce-overhead":
            mark()  # a new iteration: earlier graph outputs may be overwritten
        return step(obs_u8, goal_u8, y)

    for _ in range(warmup):
        run()
    torch.cuda.synchronize()
    t0 = time.perf_counter()
    for _ in range(steps):
        loss = run()
    torch.cuda.synchronize()
    dt = (time.perf_counter() - t0) / steps
    assert torch.isfinite(loss).item()
    return batch / dt
