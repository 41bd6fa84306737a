"""`--hints served` (issue 48): a hint-aware network trained on the holes the node serves.

Each view's hints are made from exactly the pair the network sees in that step (after scaling,
cropping, the photometric change and the swap), by the node's own function (core/guide.py:
served_hints): the guide's matcher with pad_left, its band refusal, its search range, on every
labelled view, generated scenes included. So the holes a network learns on are the served ones
(occlusions, textureless surfaces, the crop's left band with no match and no hint, SGBM's speckle
removals), not random blocks of pixels SGBM got right. A share ``scale_fraction`` of the views
gets its hints as the node makes them at input_scale SCALED_INPUT: matched on the view brought up to
the "full" frame (1 / scale), then area-averaged back (core/predictor.py: scaled_hints).

The loss weights the pixels the fusion leaves to the network (core/fusion.py: network_decided)
by ``weight``; a teacher's view gets no hints and weight 1 (its labels are SGBM's confident
pixels, the very ones the fusion pastes: it teaches matching, not filling).
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import torch

from stereonet_ros.core.fusion import network_decided
from stereonet_ros.core.guide import served_hints
from stereonet_ros.core.predictor import scaled_hints

SCALED_INPUT = 0.5  # the input_scale a share scale_fraction of the views is given hints at (the node's cheap setting)


def as_uint8(image: torch.Tensor) -> np.ndarray:
    """A sample's (3, H, W) image in [-1, 1] -> (H, W, 3) uint8 RGB, as a camera would give it
    (the datasets' images are uint8 values scaled, so this is exact for them)."""
    return ((image.float().permute(1, 2, 0).numpy() + 1.0) * 127.5).round().clip(0, 255).astype(np.uint8)


@dataclasses.dataclass(frozen=True)
class ServedHints:
    """How a `--hints served` run makes each view's hints and loss weights (module docstring).
    max_disparity: the network's D (px); hint_free_fraction: share of views given no hints (the
    network must stand alone with `guide: none`), their loss weights still those of the served
    holes; weight: loss weight of the network-decided pixels (others 1)."""

    max_disparity: int
    hint_free_fraction: float = 0.2
    weight: float = 4.0
    scale_fraction: float = 0.25

    def __post_init__(self) -> None:
        fractions = (self.hint_free_fraction, self.scale_fraction)
        if self.weight <= 0 or not all(0.0 <= fraction <= 1.0 for fraction in fractions):
            raise ValueError(f"served hints: weight {self.weight} must be above 0, hint_free_fraction "
                             f"{self.hint_free_fraction} and scale_fraction {self.scale_fraction} in [0, 1]")

    def hints(self, left: torch.Tensor, right: torch.Tensor, *, input_scale: float = 1.0) -> torch.Tensor:
        """(3, H, W) views in [-1, 1] -> (1, H, W) float32 px, the hints the node would give the
        network for this pair at ``input_scale`` (NaN where none)."""
        left_u8, right_u8 = as_uint8(left), as_uint8(right)
        if input_scale >= 1.0:
            found = served_hints(left_u8, right_u8, max_disparity=self.max_disparity)
        else:  # the view is what the network sees of a frame 1 / input_scale times larger
            height, width = left_u8.shape[:2]
            full = (round(width / input_scale), round(height / input_scale))
            frames = [cv2.resize(view, full, interpolation=cv2.INTER_LINEAR) for view in (left_u8, right_u8)]
            found = served_hints(*frames, max_disparity=self.max_disparity, input_scale=input_scale)
            found = scaled_hints(found, (width, height), width / full[0])
        return torch.from_numpy(np.ascontiguousarray(found, dtype=np.float32))[None]

    def for_view(self, view: dict, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        """A training view (its left, right, teacher) -> (hints given to the network, loss
        weights), each (1, H, W); drawn from ``generator`` (hint-free, at input_scale)."""
        nothing = torch.full_like(view["disparity"], float("nan"))
        if bool(view.get("teacher", False)):
            return nothing, torch.ones_like(view["disparity"])
        draws = torch.rand(2, generator=generator)
        scale = SCALED_INPUT if float(draws[0]) < self.scale_fraction else 1.0
        hints = self.hints(view["left"], view["right"], input_scale=scale)
        weights = 1.0 + (self.weight - 1.0) * network_decided(hints).float()
        return (nothing if float(draws[1]) < self.hint_free_fraction else hints), weights
