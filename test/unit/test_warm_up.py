"""Warm-up as served (issue 49 item 5): a compiled network warmed up by the frame's work with the
guide's hints and at input_scale meets its first real frame already compiled."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from stereonet_ros.core.model import build_stereonet, make_hint_aware
from stereonet_ros.core.predictor import StereoPredictor
from stereonet_ros.data.synthetic import SceneConfig, generate_pair
from stereonet_ros.pipeline.frame import PreparedFrame, StereoPipeline


def _compiled_graphs() -> int:
    return torch._dynamo.utils.counters["stats"]["unique_graphs"]


@pytest.mark.parametrize("hint_aware", [True, False])
def test_the_first_frame_after_the_warm_up_does_not_compile(hint_aware):
    torch.manual_seed(0)
    model = build_stereonet(k=3, refinement_levels=1, max_disparity=31, channels=8)
    model = make_hint_aware(model) if hint_aware else model
    predictor = StereoPredictor(model, device="cpu", precision="fp32", compile_model=True)
    scene = generate_pair(2, SceneConfig(height=64, width=160, max_disparity=20))
    pipeline = StereoPipeline(predictor, guide="sgbm")
    pipeline.warm_up(scene.left.shape, scene.left.dtype, "rgb", input_scale=0.5)
    compiled = _compiled_graphs()
    assert compiled > 0 and predictor._compiled is not None  # the warm-up compiled it
    frame = PreparedFrame(frame=None, left=scene.left, right=scene.right, color_order="rgb", geometry=None,
                          calibration_error=None)
    for _ in range(2):
        (served,), _ = pipeline.infer([frame], input_scale=0.5)
        assert np.isfinite(served.disparity).all()
    assert _compiled_graphs() == compiled  # neither the first real frame nor the next compiled again
