"""A faster weight gradient for the refinement's 3x3 convolutions when training on a CPU in fp32.

On an AVX2 CPU in fp32, torch's convolution weight gradient (oneDNN's backward-weights on NHWC)
took several times its forward for the same multiply-adds, and most of the adaptation's step.
Written as one matrix product per band of rows (the band's nine shifted views side by side,
``im2col`` kept small enough to stay in cache, times the band's output gradient) it is faster and
agrees with torch's within float rounding. The timings: docs/adaptation.md, "Where the defaults
come from".

So during training, on a CPU in fp32, the eligible convolutions (``groups`` 1, stride 1, square
odd kernel with "same" padding, channels-last input) compute their forward and input gradient
with torch as before and their weight (and bias) gradient this way. Nothing else changes: the
module keeps its class's parameters, state dict and forward output; under autocast, on CUDA, in
eval or without gradients it is torch's convolution exactly.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

# Where the band product was measured to pay (docs/adaptation.md, "The weight gradient: three
# routes"): training on one thread of an AVX2 CPU. On two threads torch's own backward was faster,
# and CPUs with AVX-512 were not measured: there the module is torch's convolution.
PAYS_ON_CAPABILITIES = ("AVX2",)
BAND_PIXELS = 1536  # output pixels a band: 1.8 MB of im2col at 32 channels, which stays in cache
MIN_PIXELS = 64 * 64  # smaller maps: torch's backward is fast enough, and a band's overhead dominates


def pays() -> bool:
    """Whether the band product is used where the module could use it: one torch thread on a
    CPU kind it was measured to pay on (PAYS_ON_CAPABILITIES)."""
    return torch.get_num_threads() == 1 and torch.backends.cpu.get_cpu_capability() in PAYS_ON_CAPABILITIES


def eligible(conv: nn.Conv2d) -> bool:
    """Whether ``conv`` has the form the band product handles (any channel counts, with or without bias)."""
    (kernel, kernel_width), (dilation, dilation_width) = conv.kernel_size, conv.dilation
    return (kernel == kernel_width and kernel % 2 == 1 and dilation == dilation_width and conv.groups == 1
            and conv.stride == (1, 1) and conv.padding_mode == "zeros"
            and conv.padding == (dilation * (kernel // 2),) * 2)


def weight_gradient(inputs: torch.Tensor, grad_output: torch.Tensor, *, kernel: int, dilation: int) -> torch.Tensor:
    """The weight gradient of a stride-1 "same" convolution: inputs (N, C, H, W), grad_output
    (N, O, H, W) -> (O, C, kernel, kernel), summed over the batch and every pixel, in fp32."""
    batch, channels, height, width = inputs.shape
    outputs = grad_output.shape[1]
    pad = dilation * (kernel // 2)
    padded = inputs.new_empty(batch, height + 2 * pad, width + 2 * pad, channels)  # NHWC, zero borders only
    padded[:, :pad].zero_(), padded[:, pad + height:].zero_()
    padded[:, :, :pad].zero_(), padded[:, :, pad + width:].zero_()
    padded[:, pad:pad + height, pad:pad + width] = inputs.permute(0, 2, 3, 1)
    grad = grad_output.permute(0, 2, 3, 1)  # NHWC: a view when grad_output is channels-last
    if not grad.is_contiguous():
        grad = grad.contiguous()
    taps = [(row * dilation, column * dilation) for row in range(kernel) for column in range(kernel)]
    span = len(taps) * channels
    rows = max(1, BAND_PIXELS // width)
    result = inputs.new_zeros(outputs, span)
    band = inputs.new_empty(rows, width, span)  # reused: one allocation, written in cache
    for image in range(batch):
        for top in range(0, height, rows):
            bottom = min(top + rows, height)
            columns = band[:bottom - top]
            torch.cat([padded[image, top + dy:bottom + dy, dx:dx + width] for dy, dx in taps], dim=-1, out=columns)
            result.addmm_(grad[image, top:bottom].reshape(-1, outputs).t(), columns.view(-1, span))
    return result.view(outputs, kernel, kernel, channels).permute(0, 3, 1, 2)


def aten_weight_gradient(inputs: torch.Tensor, grad_output: torch.Tensor, weight: torch.Tensor, *,
                         dilation: int) -> torch.Tensor:
    """The same weight gradient from aten with oneDNN off (its im2col + GEMM kernel): the library
    route that stereonet_bench train's aten-gradient option times against the band product."""
    pad = dilation * (weight.shape[-1] // 2)
    with torch.backends.mkldnn.flags(enabled=False):
        return torch.ops.aten.convolution_backward(grad_output, inputs, weight, None, [1, 1], [pad, pad],
                                                   [dilation, dilation], False, [0, 0], 1, [False, True, False])[1]


class _BandConvolution(torch.autograd.Function):
    @staticmethod
    def forward(ctx, inputs, weight, bias, dilation: int, route: str):
        ctx.save_for_backward(inputs, weight)
        ctx.dilation, ctx.has_bias, ctx.route = dilation, bias is not None, route
        return F.conv2d(inputs, weight, bias, padding=dilation * (weight.shape[-1] // 2), dilation=dilation)

    @staticmethod
    def backward(ctx, grad_output):
        inputs, weight = ctx.saved_tensors
        dilation, kernel = ctx.dilation, weight.shape[-1]
        grad_output = grad_output.contiguous(memory_format=torch.channels_last)
        grad_input = grad_weight = grad_bias = None
        if ctx.needs_input_grad[0]:
            pad = dilation * (kernel // 2)
            grad_input = torch.ops.aten.convolution_backward(
                grad_output, inputs, weight, None, [1, 1], [pad, pad], [dilation, dilation], False, [0, 0], 1,
                [True, False, False])[0]
        if ctx.needs_input_grad[1] and ctx.route == "aten":
            grad_weight = aten_weight_gradient(inputs, grad_output, weight, dilation=dilation)
        elif ctx.needs_input_grad[1]:
            grad_weight = weight_gradient(inputs, grad_output, kernel=kernel, dilation=dilation)
            grad_weight = grad_weight.contiguous(memory_format=torch.channels_last) \
                if weight.is_contiguous(memory_format=torch.channels_last) else grad_weight.contiguous()
        if ctx.has_bias and ctx.needs_input_grad[2]:
            grad_bias = grad_output.sum(dim=(0, 2, 3))
        return grad_input, grad_weight, grad_bias, None, None


class BandGradientConv2d(nn.Conv2d):
    """nn.Conv2d whose weight gradient is the band product (module docstring) when training on a
    CPU in fp32 with a channels-last input of at least MIN_PIXELS, where it pays(); torch's
    convolution otherwise.
    weight_route "aten": aten's weight gradient with oneDNN off instead (for the benchmark)."""

    weight_route = "band"

    def forward(self, inputs: torch.Tensor) -> torch.Tensor:
        if (torch.is_grad_enabled() and self.weight.requires_grad and inputs.device.type == "cpu"
                and inputs.dtype == torch.float32 and self.weight.dtype == torch.float32
                and not torch.is_autocast_enabled("cpu") and inputs.dim() == 4
                and inputs.shape[-2] * inputs.shape[-1] >= MIN_PIXELS
                and inputs.is_contiguous(memory_format=torch.channels_last) and pays()):
            return _BandConvolution.apply(inputs, self.weight, self.bias, self.dilation[0], self.weight_route)
        return super().forward(inputs)


def use_band_gradients(model: nn.Module) -> int:
    """Make every eligible nn.Conv2d of ``model`` a BandGradientConv2d, in place, and return how
    many. The class is swapped on the existing modules (rather than new modules built) so that
    parameters, an optimiser holding them, the state dict and deep copies (the weights' moving
    average) are untouched."""
    count = 0
    for module in model.modules():
        if type(module) is nn.Conv2d and eligible(module):
            module.__class__ = BandGradientConv2d
            count += 1
    return count
