import numpy as np
import pytest
import torch

from stereonet_ros.core.checkpoint import save_checkpoint
from stereonet_ros.core.model import build_stereonet
from stereonet_ros.core.predictor import StereoPredictor, image_to_tensor


@pytest.fixture(scope="module")
def predictor():
    torch.manual_seed(0)
    return StereoPredictor(build_stereonet(k=3, refinement_levels=2, max_disparity=63, channels=8), device="cpu")


@pytest.mark.parametrize("height,width", [(37, 50), (8, 8), (64, 96), (33, 121)])
def test_padding_returns_input_size(predictor, height, width):
    rng = np.random.default_rng(0)
    left = rng.integers(0, 256, (height, width, 3), dtype=np.uint8)
    out = predictor.predict(left, left)
    assert out.disparity.shape == (height, width) and out.disparity.dtype == np.float32
    assert out.confidence.shape == (height, width) and out.confidence.dtype == np.float32
    assert np.isfinite(out.disparity).all() and (out.confidence >= 0).all() and (out.confidence <= 1).all()


def test_normalisation_to_minus_one_one():
    assert float(image_to_tensor(np.zeros((4, 4), np.uint8)).min()) == -1.0
    assert float(image_to_tensor(np.full((4, 4), 255, np.uint8)).max()) == 1.0
    assert float(image_to_tensor(np.full((4, 4), 65535, np.uint16)).max()) == 1.0
    assert float(image_to_tensor(np.full((4, 4), 0.5, np.float32)).max()) == 0.0
    grey = image_to_tensor(np.arange(16, dtype=np.uint8).reshape(4, 4))
    assert grey.shape == (3, 4, 4) and torch.equal(grey[0], grey[2])
    rgb = np.random.default_rng(1).integers(0, 256, (5, 6, 3), dtype=np.uint8)
    assert torch.equal(image_to_tensor(rgb), image_to_tensor(rgb[..., ::-1].copy(), color_order="bgr"))


def test_bad_inputs_are_value_errors(predictor):
    good = np.zeros((32, 32), np.uint8)
    with pytest.raises(ValueError, match="differ in size"):
        predictor.predict(good, np.zeros((32, 40), np.uint8))
    with pytest.raises(ValueError, match="empty"):
        predictor.predict(np.zeros((0, 32), np.uint8), np.zeros((0, 32), np.uint8))
    with pytest.raises(ValueError, match="too small"):
        predictor.predict(np.zeros((4, 32), np.uint8), np.zeros((4, 32), np.uint8))
    bad = np.zeros((32, 32), np.float32)
    bad[3, 3] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        predictor.predict(bad, bad)
    with pytest.raises(ValueError, match="HxW or HxWx3"):
        predictor.predict(np.zeros((32, 32, 4), np.uint8), np.zeros((32, 32, 4), np.uint8))
    with pytest.raises(ValueError, match="dtype"):
        predictor.predict(good.astype(np.int64), good.astype(np.int64))
    with pytest.raises(ValueError, match="color_order"):
        predictor.predict(good, good, color_order="hsv")


def test_device_and_precision_checks():
    model = build_stereonet(k=3, refinement_levels=0, channels=8)
    with pytest.raises(ValueError, match="fp16' needs a CUDA device"):
        StereoPredictor(model, device="cpu", precision="fp16")
    with pytest.raises(ValueError, match="precision must be one of"):
        StereoPredictor(model, device="cpu", precision="int8")
    with pytest.raises(ValueError, match="unsupported device|invalid device"):
        StereoPredictor(model, device="tpu")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="CUDA is not available"):
            StereoPredictor(model, device="cuda:0")
    assert StereoPredictor(model, device="auto").device.type in ("cpu", "cuda")


def test_bf16_is_close_to_fp32(tmp_path):
    torch.manual_seed(0)
    path = save_checkpoint(tmp_path / "net.pt", build_stereonet(k=3, refinement_levels=1, max_disparity=63, channels=8))
    fp32 = StereoPredictor.from_checkpoint(path, device="cpu")
    bf16 = StereoPredictor.from_checkpoint(path, device="cpu", precision="bf16")
    rng = np.random.default_rng(2)
    left = rng.integers(0, 256, (40, 64), dtype=np.uint8)
    right = np.roll(left, -3, axis=1)
    difference = np.abs(fp32.predict(left, right).disparity - bf16.predict(left, right).disparity)
    assert float(np.median(difference)) < 0.5
    assert "k3_single" in fp32.describe() and str(path) in fp32.describe()


def test_batch_matches_single(predictor):
    rng = np.random.default_rng(3)
    pairs = [(rng.integers(0, 256, (24, 40), dtype=np.uint8), rng.integers(0, 256, (24, 40), dtype=np.uint8))
             for _ in range(3)]
    batch = predictor.predict_batch([p[0] for p in pairs], [p[1] for p in pairs])
    for (left, right), out in zip(pairs, batch):
        np.testing.assert_allclose(predictor.predict(left, right).disparity, out.disparity, atol=1e-4)
    with pytest.raises(ValueError, match="one size"):
        other = np.zeros((16, 16), np.uint8)
        predictor.predict_batch([pairs[0][0], other], [pairs[0][1], other])


def test_input_scale_runs_the_network_smaller_and_answers_at_the_input_size():
    """input_scale 0.5: the network sees the area-downscaled pair; its disparity comes back at the
    input size with values doubled (pixels of the input), confidence resized alike."""
    import cv2

    torch.manual_seed(0)
    predictor = StereoPredictor(build_stereonet(k=3, refinement_levels=1, max_disparity=63, channels=8).eval(),
                                device="cpu", precision="fp32")
    rng = np.random.default_rng(3)
    left, right = (rng.integers(0, 255, (64, 128), dtype=np.uint8) for _ in range(2))
    scaled = predictor.predict_batch([left], [right], input_scale=0.5)[0]
    small = predictor.predict(cv2.resize(left, (64, 32), interpolation=cv2.INTER_AREA),
                              cv2.resize(right, (64, 32), interpolation=cv2.INTER_AREA))
    assert scaled.disparity.shape == scaled.confidence.shape == (64, 128)
    np.testing.assert_allclose(scaled.disparity, cv2.resize(small.disparity, (128, 64)) * 2, rtol=1e-5)
    with pytest.raises(ValueError, match="smaller than the network"):
        predictor.predict_batch([left], [right], input_scale=0.1)
