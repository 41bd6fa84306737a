"""A tiny StereoNet must fit one synthetic shifted pair: the whole differentiable path works."""

import torch
import torch.nn.functional as F

from stereonet_ros.core.loss import hierarchical_loss
from stereonet_ros.core.model import build_stereonet

EPE_THRESHOLD = 0.5  # px; an untrained model is several times worse (asserted below)


def shifted_pair(height=48, width=96, disparity=10, seed=0):
    generator = torch.Generator().manual_seed(seed)
    texture = torch.rand(1, 3, height // 2, (width + 32) // 2, generator=generator)
    base = F.interpolate(texture, size=(height, width + 32), mode="bilinear", align_corners=False) * 2 - 1
    left = base[..., 16:16 + width]
    right = base[..., 16 + disparity:16 + disparity + width]  # x_right = x_left - d
    return left, right, torch.full((1, 1, height, width), float(disparity))


def end_point_error(model, left, right, target, border=16):
    model.eval()
    with torch.no_grad():
        error = (model(left, right)["disparity"] - target)[..., border:].abs().mean()
    model.train()
    return float(error)


def test_tiny_model_overfits_one_shifted_pair():
    torch.manual_seed(0)
    left, right, target = shifted_pair()
    model = build_stereonet(k=3, refinement_levels=1, max_disparity=31, channels=16)
    untrained = end_point_error(model, left, right, target)
    assert untrained > 2 * EPE_THRESHOLD
    optimizer = torch.optim.RMSprop(model.parameters(), lr=1e-3)  # the paper's optimiser
    for _ in range(120):
        loss = hierarchical_loss(model(left, right)["disparities"], target, max_disparity=31)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    trained = end_point_error(model, left, right, target)
    assert trained < EPE_THRESHOLD, f"EPE {trained:.3f} px after training (untrained {untrained:.3f})"
