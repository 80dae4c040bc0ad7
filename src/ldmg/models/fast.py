"""An opt-in faster forward of :class:`ldmg.models.unet.ConditionalUnet1D` for inference.

:class:`FastUnet1D` computes what the UNet computes, on the UNet's own parameters (shared,
not copied), in a channels-last layout (B, T, C): every 1-D convolution, the strided
downsampling and the transposed upsampling is one matrix product of a strided view of the
padded activation (im2col without a copy of the input layout) with the reshaped kernel,
and GroupNorm and FiLM work on (B, T, C) directly. The order of floating-point operations
differs from the reference kernels (oneDNN convolutions), so the outputs agree within
float32 rounding (about 1e-6 relative), not bit for bit: a rollout that sits on a decision
boundary can end differently. That is why it is opt-in (:func:`accelerate`), never the
default; the default path keeps every pinned count.
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ldmg.models.unet import ConditionalResidualBlock1D, ConditionalUnet1D, Conv1dBlock


def _conv_cl(h: Tensor, conv: nn.Conv1d) -> Tensor:
    """``conv`` (stride 1 or 2, padding k // 2 or given) on channels-last h (B, T, C)."""
    b, t, c = h.shape
    k, s, p = conv.kernel_size[0], conv.stride[0], conv.padding[0]
    w = conv.weight  # (Cout, Cin, K)
    cout = w.shape[0]
    wm = w.permute(2, 1, 0).reshape(k * c, cout)  # rows: (tap, channel)
    if k == 1 and s == 1:
        out = h.reshape(b * t, c) @ wm
    else:
        hp = F.pad(h, (0, 0, p, p)) if p else h
        tp = hp.shape[1]
        tout = (tp - k) // s + 1
        hp = hp.contiguous()
        cols = hp.as_strided((b, tout, k, c), (tp * c, s * c, c, 1)).reshape(b * tout, k * c)
        out = cols @ wm
        t = tout
    if conv.bias is not None:
        out = out + conv.bias
    return out.view(b, t, cout)


def _deconv_cl(h: Tensor, deconv: nn.ConvTranspose1d) -> Tensor:
    """``ConvTranspose1d(c, c, 4, 2, 1)`` on channels-last h (B, T, C) -> (B, 2T, Cout):
    out[2m] = x[m] W1 + x[m-1] W3, out[2m+1] = x[m] W2 + x[m+1] W0, one product of the
    windows [m-1, m, m+1] with a (3C, 2 Cout) kernel."""
    b, t, c = h.shape
    w = deconv.weight  # (Cin, Cout, 4)
    cout = w.shape[1]
    z = torch.zeros(c, cout, dtype=w.dtype, device=w.device)
    even = torch.cat([w[:, :, 3], w[:, :, 1], z], 0)
    odd = torch.cat([z, w[:, :, 2], w[:, :, 0]], 0)
    wm = torch.stack([even, odd], 1).reshape(3 * c, 2 * cout)
    hp = F.pad(h, (0, 0, 1, 1)).contiguous()
    cols = hp.as_strided((b, t, 3, c), ((t + 2) * c, c, c, 1)).reshape(b * t, 3 * c)
    out = cols @ wm
    if deconv.bias is not None:
        out = out.view(b * t, 2, cout) + deconv.bias
    return out.reshape(b, 2 * t, cout)


def _group_norm_cl(h: Tensor, gn: nn.GroupNorm) -> Tensor:
    b, t, c = h.shape
    g = gn.num_groups
    hg = h.view(b, t, g, c // g)
    var, mean = torch.var_mean(hg, dim=(1, 3), keepdim=True, correction=0)
    y = (hg - mean) * torch.rsqrt(var + gn.eps)
    return torch.addcmul(gn.bias, y.view(b, t, c), gn.weight)


def _block_cl(h: Tensor, blk: Conv1dBlock) -> Tensor:
    conv, gn, _ = blk
    return F.mish(_group_norm_cl(_conv_cl(h, conv), gn))


def _res_cl(h: Tensor, cond: Tensor, res: ConditionalResidualBlock1D) -> Tensor:
    out = _block_cl(h, res.block1)
    scale, bias = res.film(cond).unsqueeze(1).chunk(2, dim=-1)
    out = torch.addcmul(bias, scale, out)
    out = _block_cl(out, res.block2)
    skip = _conv_cl(h, res.residual) if isinstance(res.residual, nn.Conv1d) else h
    return out + skip


class FastUnet1D(nn.Module):
    """The channels-last, matrix-product forward of ``unet`` (its parameters, shared);
    ``forward(x (B, T, Da), k (B,), global_cond (B, G)) -> (B, T, Da)`` as the UNet's."""

    def __init__(self, unet: ConditionalUnet1D) -> None:
        super().__init__()
        self.unet = unet

    def forward(self, x: Tensor, k: Tensor, global_cond: Tensor) -> Tensor:
        u = self.unet
        if k.ndim == 0:
            k = k.expand(x.shape[0])
        cond = torch.cat([u.step_encoder(k), global_cond], dim=-1)
        h = x
        skips = []
        for res1, res2, downsample in u.down:
            h = _res_cl(_res_cl(h, cond, res1), cond, res2)
            skips.append(h)
            if isinstance(downsample, nn.Conv1d):
                h = _conv_cl(h, downsample)
        for res in u.mid:
            h = _res_cl(h, cond, res)
        for res1, res2, upsample in u.up:
            h = torch.cat([h, skips.pop()], dim=-1)
            h = _res_cl(_res_cl(h, cond, res1), cond, res2)
            h = _deconv_cl(h, upsample)
        blk, out_conv = u.final
        return _conv_cl(_block_cl(h, blk), out_conv)


def accelerate(policy: Any, compile: bool = False) -> Any:
    """Opt in: make ``policy.denoise`` (a :class:`ldmg.models.DiffusionPolicy`) run
    :class:`FastUnet1D` on its UNet's parameters (``compile``: under ``torch.compile``,
    inductor; needs a C++ compiler). Returns the policy. Changes the order of
    floating-point operations (see the module's note), so the counts of an evaluation with
    it can differ from the default's by borderline rollouts."""
    fast: Any = FastUnet1D(policy.unet)
    if compile:
        fast = torch.compile(fast, dynamic=False)
    unet = policy.unet

    def denoise(x: Tensor, k: Tensor, cond: dict[str, Any]) -> Tensor:
        if k.ndim == 0:
            k = k.expand(x.shape[0])
        return fast(x, k.to(x.device), cond["global_cond"])

    policy.denoise = denoise
    policy._fast_unet = (unet, fast)
    return policy
