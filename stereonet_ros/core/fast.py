"""The fast inference path: the same network, rewritten once for speed, outputs within tolerance.

Steps, each measured by `stereonet_bench model` (docs/speed.md):
* fold every batch norm into the convolution before it (eval mode: BN is an affine map per
  channel), removing a full read and write of every feature map;
* cast the weights to the inference dtype (bf16 on CPU, fp16 on CUDA) instead of autocasting each
  call: on this CPU a native-bf16 channels-last convolution runs ~4x faster than an autocast one,
  which re-casts weights and activations every call. Soft argmin and the disparity itself stay
  fp32 (core/model.py keeps the disparity path in its own dtype);
* channels_last (NHWC / NDHWC) memory format, which oneDNN and cuDNN prefer;
* optionally torch.compile (inductor) for kernel fusion, and cudnn.benchmark on CUDA.
"""

from __future__ import annotations

import copy

import torch
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval

from stereonet_ros.core.model import StereoNet


def fold_batchnorm(model: nn.Module) -> nn.Module:
    """A copy of ``model`` (eval mode) where each Conv -> BatchNorm pair inside an nn.Sequential
    becomes one Conv with bias (torch's fuse_conv_bn_eval), the BatchNorm an Identity."""
    folded = copy.deepcopy(model).eval()
    for module in folded.modules():
        if not isinstance(module, nn.Sequential):
            continue
        children = list(module.children())
        for index in range(len(children) - 1):
            conv, norm = children[index], children[index + 1]
            if isinstance(conv, (nn.Conv2d, nn.Conv3d)) and isinstance(norm, (nn.BatchNorm2d, nn.BatchNorm3d)):
                module[index] = fuse_conv_bn_eval(conv, norm)
                module[index + 1] = nn.Identity()
    return folded


def prepare_for_inference(model: StereoNet, *, device: torch.device, dtype: torch.dtype | None,
                          channels_last: bool = True) -> nn.Module:
    """The network ready to run: BN folded, weights in ``dtype`` (None = fp32), memory format.
    The returned module takes inputs already in ``dtype`` and memory format (see
    ``input_transform``); the predictor compiles it when asked to."""
    fast = fold_batchnorm(model).to(device)
    if dtype is not None:
        fast = fast.to(dtype)
    if channels_last:
        to_channels_last(fast)
    if device.type == "cuda":
        torch.backends.cudnn.benchmark = True
    return fast


def to_channels_last(model: nn.Module) -> nn.Module:
    """Every convolution's weights in place as NHWC (2D) or NDHWC (3D, the cost filter): the
    formats oneDNN and cuDNN prefer. ``Module.to(memory_format=...)`` alone would give the 3D
    weights the 2D format."""
    for module in model.modules():
        if isinstance(module, nn.Conv2d):
            module.to(memory_format=torch.channels_last)
        elif isinstance(module, nn.Conv3d):
            module.to(memory_format=torch.channels_last_3d)
    return model


def input_transform(batch: torch.Tensor, *, dtype: torch.dtype | None, channels_last: bool) -> torch.Tensor:
    if dtype is not None:
        batch = batch.to(dtype)
    return batch.contiguous(memory_format=torch.channels_last) if channels_last else batch
