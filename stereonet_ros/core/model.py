"""StereoNet (Khamis et al., ECCV 2018), section 3, in pure PyTorch.

Nothing here knows about ROS or image files: tensors in, tensors out.

Shapes use B = batch, C = channels, H x W = input size, h x w = the coarse size H/2^K x W/2^K and
N = number of disparity candidates at the coarse resolution. Disparities are in pixels of the
resolution they are returned at, positive, with the left-image convention x_right = x_left - d.

Choices the paper leaves open, and what we chose (also listed in docs/architecture.md):

* Residual blocks hold two 3x3 convolutions (He et al. basic block): conv-BN-LeakyReLU-conv-BN, the
  skip added, then LeakyReLU. With that block the parameter counts match a published
  re-implementation (0.40 M for K=3 single, 0.62 M for K=3 multi), which a one-convolution block
  would not.
* Convolutions followed by batch norm carry no bias (the norm's shift makes it redundant); the
  final, un-normalised convolutions of each network do.
* Candidates: N = (D + 1) // 2^K coarse disparities 0 .. N-1 (24 for D = 192, K = 3), so the
  cost volume is h x w x N as in the paper's "W/2^K x H/2^K x (D+1)/2^K".
* Columns where the shifted right feature does not exist (x < d) are set to zero in the cost
  volume, i.e. "no evidence". The 3D filter sees a dense volume and learns from the zeros; we do
  not mask the softmax because the filtered cost at those cells is still informed by neighbours.
* Soft argmin over -cost (paper eq. 2). Confidence is the softmax probability mass within one
  coarse candidate of the soft-argmin value: high when the distribution is one sharp peak.
* Refinement hierarchy: ``refinement_levels = L`` refines at the L finest scales
  1/2^(L-1), ..., 1/2, 1. L = K is the paper's "multi", L = 1 its "single" (coarse straight to
  full resolution), L = 0 returns the coarse disparity bilinearly upsampled.
* Colour guide at each level: the input image resized with area averaging (bilinear for
  upsampling is not needed, guides are never larger than the input).
* Bilinear upsampling uses align_corners=False, and disparities are multiplied by the width
  scale factor, so a constant disparity field keeps its meaning at every level.
* Hints (issue 43; not in the paper): a classical matcher's confident disparities, NaN where it is
  silent. A hint-aware network (``hints=1``) gives every refinement network two more input
  channels: the hints' offset from the disparity being refined (hint - d, 0 where none) and the
  share of hinted pixels, both at that level's scale (block means), through a convolution of
  their own added to the first one's normalised output. The offset rather than the hint itself, so
  that a convolution, which is linear, can pass a hint through as the residual it asks for. Its
  weights start at zero, so a file made hint-aware from an unguided one gives exactly that one's
  output until it is fine-tuned.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

LEAKY_SLOPE = 0.2  # paper, section 3.1: leaky ReLU with alpha = 0.2


@dataclasses.dataclass(frozen=True)
class StereoNetConfig:
    """Everything needed to rebuild a network; it travels inside every checkpoint.

    k: number of stride-2 downsampling convolutions (3 or 4; the cost volume is at 1/2^k).
    refinement_levels: 0..k refinement networks, applied at the finest scales.
    max_disparity: D, the largest disparity searched, in full-resolution pixels.
    channels: feature width (32 in the paper), shared by every network.
    in_channels: image channels (3 for colour; grey inputs are replicated by the predictor).
    hints: 1 when every refinement network also takes the guide's hints (see the module docstring).
    """

    k: int = 3
    refinement_levels: int = 3
    max_disparity: int = 192
    channels: int = 32
    in_channels: int = 3
    hints: int = 0  # 1: hint-aware refinement (the hints enter every refinement network)

    def __post_init__(self) -> None:
        if self.k not in (3, 4):
            raise ValueError(f"k must be 3 or 4 (the paper's variants), got {self.k}")
        if not 0 <= self.refinement_levels <= self.k:
            raise ValueError(
                f"refinement_levels must be in 0..k={self.k}, got {self.refinement_levels}")
        if self.num_candidates < 2:
            raise ValueError(
                f"max_disparity={self.max_disparity} gives fewer than 2 candidates at 1/2^{self.k}; "
                f"it must be at least {2 * 2 ** self.k - 1}")
        if self.channels < 1 or self.in_channels < 1:
            raise ValueError("channels and in_channels must be positive")
        if self.hints not in (0, 1):
            raise ValueError(f"hints must be 0 (unguided) or 1 (hint-aware refinement), got {self.hints}")

    @property
    def downsample_factor(self) -> int:
        return 2 ** self.k

    @property
    def num_candidates(self) -> int:
        """N = (D + 1) // 2^K coarse disparity candidates 0..N-1."""
        return (self.max_disparity + 1) // self.downsample_factor

    @property
    def variant_name(self) -> str:
        """Short name used for shipped weights, e.g. ``k3_multi``, ``k4_single``, ``k3_l2``."""
        if self.refinement_levels == self.k:
            tag = "multi"
        elif self.refinement_levels == 1:
            tag = "single"
        else:
            tag = f"l{self.refinement_levels}"
        return f"k{self.k}_{tag}"

    def to_dict(self) -> dict[str, int]:
        values = dataclasses.asdict(self)
        if not self.hints:  # an unguided network's checkpoint stays what older releases read
            del values["hints"]
        return values

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> StereoNetConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(values) - known
        if unknown:
            raise ValueError(f"unknown StereoNetConfig fields: {sorted(unknown)}")
        return cls(**{key: int(value) for key, value in values.items()})


def _conv_bn_act(in_ch: int, out_ch: int, *, dilation: int = 1) -> list[nn.Module]:
    return [
        nn.Conv2d(in_ch, out_ch, 3, padding=dilation, dilation=dilation, bias=False),
        nn.BatchNorm2d(out_ch),
        nn.LeakyReLU(LEAKY_SLOPE),
    ]


class ResidualBlock(nn.Module):
    """Basic residual block of 3x3 convolutions, BN and leaky ReLU (sections 3.1 and 3.2).

    Used six times in the feature network (dilation 1) and in each refinement network
    (dilations 1, 2, 4, 8, 1, 1). Shape-preserving: (B, C, H, W) -> (B, C, H, W).
    """

    def __init__(self, channels: int, *, dilation: int = 1) -> None:
        super().__init__()
        self.body = nn.Sequential(
            *_conv_bn_act(channels, channels, dilation=dilation),
            nn.Conv2d(channels, channels, 3, padding=dilation, dilation=dilation, bias=False),
            nn.BatchNorm2d(channels),
        )
        self.activation = nn.LeakyReLU(LEAKY_SLOPE)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.activation(x + self.body(x))


class FeatureNetwork(nn.Module):
    """Siamese feature extractor (section 3.1.1), shared by both views.

    K 5x5 stride-2 convolutions at 32 channels, 6 residual blocks, a final plain 3x3 convolution.
    (B, in_channels, H, W) -> (B, channels, ceil(H/2^K), ceil(W/2^K)).
    """

    def __init__(self, *, k: int, in_channels: int, channels: int) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        for index in range(k):
            # Downsampling convolutions: the paper gives no norm for them; we add none and keep a
            # bias, so these layers are the "about 0.026 M each" of the published counts.
            layers += [
                nn.Conv2d(in_channels if index == 0 else channels, channels, 5, stride=2, padding=2),
            ]
        self.downsample = nn.Sequential(*layers)
        self.residual = nn.Sequential(*[ResidualBlock(channels) for _ in range(6)])
        self.output = nn.Conv2d(channels, channels, 3, padding=1)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return self.output(self.residual(self.downsample(image)))


def difference_cost_volume(left: torch.Tensor, right: torch.Tensor, num_candidates: int) -> torch.Tensor:
    """Difference cost volume (section 3.1.2) at the coarse resolution.

    left, right: (B, C, h, w) features. Returns (B, C, N, h, w) where entry [:, :, d, y, x] is
    left[..., y, x] - right[..., y, x - d], and zero where x - d < 0 (see the module docstring).
    Built from N shifted views of the zero-padded right features and one broadcast mask: no
    in-place writes and no shape-dependent Python, so it exports to ONNX with dynamic sizes.
    """
    if left.shape != right.shape:
        raise ValueError(f"left and right features differ in shape: {tuple(left.shape)} vs {tuple(right.shape)}")
    width = left.shape[-1]
    padded = F.pad(right, (num_candidates - 1, 0))
    shifted = torch.stack([padded[..., num_candidates - 1 - d: num_candidates - 1 - d + width]
                           for d in range(num_candidates)], dim=2)
    columns = torch.arange(width, device=left.device)
    exists = (columns.view(1, -1) >= torch.arange(num_candidates, device=left.device).view(-1, 1))
    return (left.unsqueeze(2) - shifted) * exists.view(1, 1, num_candidates, 1, width).to(left.dtype)


class CostFilter(nn.Module):
    """Cost volume filtering (section 3.1.2): four 3x3x3 conv + BN + leaky ReLU, then a 3x3x3
    convolution to one channel without norm or activation.

    (B, C, N, h, w) -> (B, N, h, w) matching cost (lower = better match).
    """

    def __init__(self, *, channels: int) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        for _ in range(4):
            layers += [
                nn.Conv3d(channels, channels, 3, padding=1, bias=False),
                nn.BatchNorm3d(channels),
                nn.LeakyReLU(LEAKY_SLOPE),
            ]
        layers.append(nn.Conv3d(channels, 1, 3, padding=1))
        self.layers = nn.Sequential(*layers)

    def forward(self, volume: torch.Tensor) -> torch.Tensor:
        return self.layers(volume).squeeze(1)


def soft_argmin(cost: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Differentiable argmin (section 3.1.3, eq. 2) and a confidence from the same softmax.

    cost: (B, N, h, w), lower is better. Returns disparity (B, 1, h, w) in coarse pixels
    (candidate index units) and confidence (B, 1, h, w) in 0..1: the probability mass within one
    candidate of the returned disparity.
    """
    probability = torch.softmax(-cost.float(), dim=1)
    candidates = torch.arange(cost.shape[1], device=cost.device, dtype=probability.dtype).view(1, -1, 1, 1)
    disparity = (probability * candidates).sum(dim=1, keepdim=True)
    near = (candidates - disparity).abs() <= 1.0
    confidence = (probability * near).sum(dim=1, keepdim=True).clamp(0.0, 1.0)
    return disparity, confidence


def pad_to_multiple(tensor: torch.Tensor, factor: int, *, value: float | None = None) -> torch.Tensor:
    """Pad (..., H, W) at the right and bottom to multiples of ``factor`` (2^K, what the network
    needs), so no pixel moves and disparities keep their meaning: edge replication for images
    (``value`` None), the constant ``value`` otherwise (NaN for ground truth: "unknown")."""
    height, width = tensor.shape[-2:]
    return pad_to_size(tensor, (height + (-height) % factor, width + (-width) % factor), value=value)


def pad_to_size(tensor: torch.Tensor, size: tuple[int, int], *, value: float | None = None) -> torch.Tensor:
    """Pad (..., H, W) at the right and bottom to ``size`` (H', W') >= (H, W), as pad_to_multiple
    does (edge replication for images, the constant ``value`` otherwise)."""
    height, width = tensor.shape[-2:]
    if size[0] < height or size[1] < width:
        raise ValueError(f"cannot pad {width}x{height} to the smaller {size[1]}x{size[0]}")
    padding = (0, size[1] - width, 0, size[0] - height)
    if not any(padding):
        return tensor
    if value is None:
        return F.pad(tensor, padding, mode="replicate")
    return F.pad(tensor, padding, value=value)


def upsample_disparity(disparity: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Bilinear upsampling of a disparity map, values scaled by the width ratio.

    disparity: (B, 1, h, w) pixels at that resolution; returns (B, 1, *size) in pixels of ``size``.
    """
    scale = size[1] / disparity.shape[-1]
    return F.interpolate(disparity, size=size, mode="bilinear", align_corners=False) * scale


HINT_CHANNELS = 2  # a hint-aware refinement's extra inputs: the hints' offset and their share


def hints_at_scale(hints: torch.Tensor, scale: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The hints as a refinement at 1/scale sees them: block means over scale x scale pixels.

    hints: (B, 1, H, W) disparities in full-resolution px, NaN where the matcher is silent; H and W
    multiples of ``scale``. Returns (disparity, share), each (B, 1, H/scale, W/scale): the mean of
    a block's hints in px of that scale (0 where it has none) and the share of its pixels hinted
    (0..1).
    """
    known = torch.isfinite(hints)
    values = torch.where(known, hints, torch.zeros_like(hints))
    share = known.to(hints.dtype)
    if scale > 1:
        share = F.avg_pool2d(share, scale)
        values = F.avg_pool2d(values, scale)
    disparity = torch.where(share > 0, values / share.clamp_min(1e-6) / scale, torch.zeros_like(values))
    return disparity, share


class RefinementNetwork(nn.Module):
    """Edge-aware refinement (section 3.2): predicts a disparity residual guided by colour.

    Input: the upsampled disparity (B, 1, H', W') and the colour image resized to H' x W'
    (B, in_channels, H', W'). A 3x3 conv to 32 channels, six residual blocks with dilations
    1, 2, 4, 8, 1, 1, a plain 3x3 conv to one channel; output ReLU(disparity + residual).
    With ``hints`` a second 3x3 convolution (``hint_input``, no bias, weights starting at zero)
    takes the hints at this scale (hints_at_scale: their offset from the disparity and their
    share) and its output joins the first one's after its batch norm, before the activation: so
    a shipped file's weights, batch statistics and folding are untouched, and the hint weights
    can learn at their own rate (stereonet_train --hint-lr-scale).
    """

    DILATIONS = (1, 2, 4, 8, 1, 1)

    def __init__(self, *, in_channels: int, channels: int, hints: bool = False) -> None:
        super().__init__()
        self.input = nn.Sequential(*_conv_bn_act(in_channels + 1, channels))
        self.hint_input = nn.Conv2d(HINT_CHANNELS, channels, 3, padding=1, bias=False) if hints else None
        if self.hint_input is not None:
            nn.init.zeros_(self.hint_input.weight)
        self.residual = nn.Sequential(*[ResidualBlock(channels, dilation=d) for d in self.DILATIONS])
        self.output = nn.Conv2d(channels, 1, 3, padding=1)

    def forward(self, disparity: torch.Tensor, guide: torch.Tensor,
                hints: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
        if disparity.shape[-2:] != guide.shape[-2:]:
            raise ValueError(f"disparity {tuple(disparity.shape)} and guide {tuple(guide.shape)} differ in size")
        # The disparity itself stays in its own (fp32) precision: a bf16 or fp16 network computes
        # only the residual, so subpixel values are not rounded to the half-precision grid.
        conv, norm, activation = self.input
        features = norm(conv(torch.cat([disparity.to(guide.dtype), guide], dim=1)))
        if self.hint_input is not None and hints is not None:  # no hints: an empty mask adds nothing
            hint, share = hints
            if hint.shape[-2:] != disparity.shape[-2:]:
                raise ValueError(f"hints {tuple(hint.shape)} and disparity {tuple(disparity.shape)} differ in size")
            offset = torch.where(share > 0, hint - disparity, torch.zeros_like(disparity))
            features = features + self.hint_input(torch.cat([offset, share], dim=1).to(guide.dtype))
        features = self.residual(activation(features))
        return F.relu(disparity + self.output(features).to(disparity.dtype))


def guide_cost_volume(cost: torch.Tensor, hints: torch.Tensor, *, gain: float = 10.0,
                      width: float = 1.0) -> torch.Tensor:
    """The guided cost volume (Poggi et al., "Guided Stereo Matching", CVPR 2019), the guide's
    second way: at hinted cells the softmax's probabilities are multiplied by
    (1 - v) + v * gain * exp(-(d - h)^2 / (2 width^2)), i.e. -log of that is added to the cost.

    cost: (B, N, h, w), lower is better; hints: (B, 1, H, W) full-resolution px, NaN where none,
    H = h * 2^K. A coarse cell is hinted (v = 1) where at least half its pixels are; h is their
    mean divided by 2^K, in candidate units like ``width``. Returns the (B, N, h, w) cost.
    """
    scale = hints.shape[-1] // cost.shape[-1]
    hint, share = hints_at_scale(hints, scale)
    hinted = (share >= 0.5).to(cost.dtype)
    candidates = torch.arange(cost.shape[1], device=cost.device, dtype=cost.dtype).view(1, -1, 1, 1)
    weight = (1 - hinted) + hinted * gain * torch.exp(-(candidates - hint.to(cost.dtype)) ** 2 / (2 * width ** 2))
    return cost - torch.log(weight.clamp_min(1e-12))


class StereoNet(nn.Module):
    """The whole network: features, cost volume, filtering, soft argmin, hierarchical refinement.

    forward(left, right) with images (B, in_channels, H, W), normalised to [-1, 1], H and W
    multiples of 2^K (the predictor pads). ``hints`` (B, 1, H, W), full-resolution px, NaN where
    none: a hint-aware network's refinements take them (none: an empty mask); ``volume_guide``
    (gain, width) also applies them to the cost volume (guide_cost_volume), any network. Returns a
    dict:

    * ``disparities``: list of (B, 1, H_l, W_l) disparities, coarsest first: the cost-volume
      output at 1/2^K, then one per refinement level. Pixels of their own resolution.
    * ``disparity``: (B, 1, H, W) the finest, at input resolution (upsampled if it is not).
    * ``confidence``: (B, 1, H, W) in 0..1, from the cost-volume softmax, upsampled.
    """

    def __init__(self, config: StereoNetConfig) -> None:
        super().__init__()
        self.config = config
        self.features = FeatureNetwork(k=config.k, in_channels=config.in_channels, channels=config.channels)
        self.cost_filter = CostFilter(channels=config.channels)
        self.refinements = nn.ModuleList(
            RefinementNetwork(in_channels=config.in_channels, channels=config.channels, hints=bool(config.hints))
            for _ in range(config.refinement_levels))

    def refinement_scales(self) -> list[int]:
        """Downsampling factor (1 = full resolution) at which each refinement runs, coarse to fine."""
        return [2 ** level for level in reversed(range(self.config.refinement_levels))]

    def forward(self, left: torch.Tensor, right: torch.Tensor, hints: torch.Tensor | None = None, *,
                volume_guide: tuple[float, float] | None = None) -> dict[str, Any]:
        self._check_inputs(left, right, hints)
        height, width = left.shape[-2:]
        both = self.features(torch.cat([left, right], dim=0))  # one pass: shared weights, one kernel launch
        left_features, right_features = both.chunk(2, dim=0)
        cost = self.cost_filter(difference_cost_volume(left_features, right_features, self.config.num_candidates))
        if volume_guide is not None and hints is not None:
            cost = guide_cost_volume(cost.float(), hints.float(), gain=volume_guide[0], width=volume_guide[1])
        coarse, coarse_confidence = soft_argmin(cost)
        disparities = [coarse]
        disparity = coarse
        use_hints = hints is not None and bool(self.config.hints)
        for scale, refine in zip(self.refinement_scales(), self.refinements):
            size = (height // scale, width // scale)
            guide = left if scale == 1 else F.avg_pool2d(left, scale)  # = area resize: H, W are multiples of 2^K
            disparity = refine(upsample_disparity(disparity, size), guide,
                               hints_at_scale(hints.float(), scale) if use_hints else None)
            disparities.append(disparity)
        full = disparity if disparity.shape[-2:] == (height, width) else upsample_disparity(disparity, (height, width))
        confidence = F.interpolate(coarse_confidence, size=(height, width), mode="bilinear", align_corners=False)
        return {"disparities": disparities, "disparity": full, "confidence": confidence}

    def _check_inputs(self, left: torch.Tensor, right: torch.Tensor, hints: torch.Tensor | None) -> None:
        if left.dim() != 4 or left.shape != right.shape:
            raise ValueError(f"expected left and right of equal shape (B, C, H, W), got {tuple(left.shape)} "
                             f"and {tuple(right.shape)}")
        if hints is not None and tuple(hints.shape) != (left.shape[0], 1, *left.shape[-2:]):
            raise ValueError(f"expected hints of shape (B, 1, H, W) = {(left.shape[0], 1, *left.shape[-2:])}, got "
                             f"{tuple(hints.shape)}")
        if left.shape[1] != self.config.in_channels:
            raise ValueError(f"expected {self.config.in_channels} channels, got {left.shape[1]}")
        factor = self.config.downsample_factor
        if left.shape[-2] % factor or left.shape[-1] % factor:
            raise ValueError(f"height and width must be multiples of 2^K = {factor}, got "
                             f"{left.shape[-2]}x{left.shape[-1]} (the predictor pads for you)")


def build_stereonet(*, k: int = 3, refinement_levels: int | None = None, max_disparity: int = 192,
                    channels: int = 32, hints: int = 0) -> StereoNet:
    """A StereoNet of the given shape; refinement_levels defaults to k (the paper's multi)."""
    levels = k if refinement_levels is None else refinement_levels
    return StereoNet(StereoNetConfig(k=k, refinement_levels=levels, max_disparity=max_disparity, channels=channels,
                                     hints=hints))


def make_hint_aware(model: StereoNet) -> StereoNet:
    """A hint-aware copy of an unguided network (the guide's third way, before fine-tuning): the
    same weights, and each refinement's ``hint_input`` at zero, so its output equals ``model``'s
    with or without hints until it is trained."""
    if model.config.hints:
        raise ValueError("the network is hint-aware already")
    aware = StereoNet(dataclasses.replace(model.config, hints=1))
    missing, unexpected = aware.load_state_dict(model.state_dict(), strict=False)
    if unexpected or any(".hint_input." not in name for name in missing):
        raise ValueError(f"the weights do not fit a hint-aware {model.config.variant_name}")
    return aware.train(model.training)


def stereonet_k3_single(**kwargs: Any) -> StereoNet:
    """The paper's 8x, single refinement."""
    return build_stereonet(k=3, refinement_levels=1, **kwargs)


def stereonet_k3_multi(**kwargs: Any) -> StereoNet:
    """The paper's 8x, multi (hierarchical) refinement."""
    return build_stereonet(k=3, refinement_levels=3, **kwargs)


def stereonet_k4_single(**kwargs: Any) -> StereoNet:
    """The paper's 16x, single refinement."""
    return build_stereonet(k=4, refinement_levels=1, **kwargs)


def stereonet_k4_multi(**kwargs: Any) -> StereoNet:
    """The paper's 16x, multi (hierarchical) refinement."""
    return build_stereonet(k=4, refinement_levels=4, **kwargs)


def count_parameters(model: nn.Module) -> int:
    return sum(parameter.numel() for parameter in model.parameters())
