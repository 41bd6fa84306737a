"""stereonet_adapt on real bags written by rosbags: a recording of generated scenes with a known
disparity is adapted for a few dozen steps; the held-back figure improves, and so does the error
against the known disparity (which the adaptation never reads). Bad inputs give their errors and
leave no output."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from stereonet_ros.bag.io import MessageFactory, bag_writer
from stereonet_ros.bag.sample_bag import write_bag
from stereonet_ros.core.checkpoint import load_checkpoint, save_checkpoint
from stereonet_ros.core.matcher import MatcherSettings
from stereonet_ros.core.model import build_stereonet
from stereonet_ros.core.predictor import StereoPredictor
from stereonet_ros.data.synthetic import SceneConfig, generate_pair
from stereonet_ros.pipeline.messages import ImageFields
from stereonet_ros.tools import adapt

SCENES = [generate_pair(40 + index, SceneConfig(height=96, width=192, max_disparity=40.0, min_surfaces=2,
                                                max_surfaces=5)) for index in range(8)]
CALIBRATION = {"fx": 200.0, "fy": 200.0, "cx_left": 96.0, "cx_right": 96.0, "cy": 48.0, "baseline": 0.1}


def _write_pairs(folder, scenes):
    pairs = []
    for index, scene in enumerate(scenes):
        for side, view in (("left", scene.left), ("right", scene.right)):
            (folder / side).mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(folder / side / f"{index:06d}.png"), view[..., ::-1])
        pairs.append((f"{index:06d}", folder / "left" / f"{index:06d}.png", folder / "right" / f"{index:06d}.png"))
    return pairs


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """A tiny starting network, its YAML, and an mcap recording of the eight scenes (bgr8)."""
    root = tmp_path_factory.mktemp("adapt")
    torch.manual_seed(0)
    start = save_checkpoint(root / "start.pt", build_stereonet(k=3, refinement_levels=1, max_disparity=63, channels=8),
                            metadata={"data": "test: untrained"})
    yaml = root / "params.yaml"
    yaml.write_text(f"/**:\n  ros__parameters:\n    k: 3\n    refinement_levels: 1\n    max_disparity: 63\n"
                    f"    weights: {start}\n    device: cpu\n    precision: fp32\n    compile: false\n")
    pairs = _write_pairs(root / "pairs", SCENES)
    write_bag(root / "bag", pairs, CALIBRATION, frames=len(pairs), colour=True)
    return root, start, yaml


def _known_error(weights, indices) -> float:
    """EPE against the generator's true disparity on the given scenes (pixels inside the range)."""
    predictor = StereoPredictor.from_weights(str(weights), k=3, refinement_levels=1, max_disparity=63, device="cpu",
                                             precision="fp32")
    errors = []
    for index in indices:
        scene = SCENES[index]
        disparity = predictor.predict(scene.left, scene.right, color_order="rgb").disparity
        valid = (~scene.occlusion_left) & (scene.disparity_left < 63)
        valid[:, :40] = False
        errors.append(np.abs(disparity - scene.disparity_left)[valid].mean())
    return float(np.mean(errors))


def test_adapting_a_recording_improves_held_back_and_true_error_and_resumes(recording, capsys):
    root, start, yaml = recording
    output = root / "adapted.pt"
    common = [str(root / "bag"), "--output", str(output), "--params-file", str(yaml), "--lr", "5e-4",
              "--evaluate-every", "10", "--patience", "100", "--minutes", "5", "--no-progress", "--threads", "1"]
    assert adapt.main([*common, "--max-steps", "120"]) == 0
    metadata = load_checkpoint(output, expected={"k": 3, "refinement_levels": 1}).metadata["adaptation"]
    assert metadata["frames_used"] == 8 and len(metadata["frames_held_back"]) == 2
    assert metadata["after"]["teacher_epe_px"] < 0.8 * metadata["before"]["teacher_epe_px"], metadata
    held = [2, 6]  # one in four, from the middle of each block: the frames the adaptation never trained on
    assert metadata["frames_held_back"] == sorted(metadata["frames_held_back"]) and metadata["steps"] == 120
    assert _known_error(output, held) < 0.8 * _known_error(start, held)
    printed = capsys.readouterr().out
    assert "EPE vs teacher (px)" in printed and "120 steps" in printed
    # The same command continues from the saved state.
    assert adapt.main([*common, "--max-steps", "130"]) == 0
    resumed = load_checkpoint(output).metadata["adaptation"]
    assert resumed["steps"] == 130 and resumed["before"] == metadata["before"]


def test_a_folder_of_pairs_adapts_without_ros(recording, tmp_path):
    root, _, yaml = recording
    output = tmp_path / "folder.pt"
    assert adapt.main([str(root / "pairs"), "--output", str(output), "--params-file", str(yaml), "--max-steps", "3",
                       "--evaluate-every", "3", "--no-progress", "--threads", "1"]) == 0
    assert load_checkpoint(output).metadata["adaptation"]["frames_used"] == 8


def test_bad_inputs_give_their_errors_and_leave_no_output(recording, tmp_path, capsys):
    root, start, yaml = recording
    output = tmp_path / "never.pt"
    # Too few frames: a recording of three pairs.
    write_bag(tmp_path / "short", _write_pairs(tmp_path / "short_pairs", SCENES[:3]), CALIBRATION, frames=3)
    cases = [
        ([str(tmp_path / "short"), "--output", str(output), "--params-file", str(yaml)], 2, "3 usable stereo pairs"),
        ([str(root / "bag"), "--output", str(tmp_path / "missing" / "x.pt"), "--params-file", str(yaml)], 2,
         "does not exist"),
        ([str(tmp_path / "nothing_here"), "--output", str(output), "--params-file", str(yaml)], 1, "does not exist"),
        ([str(tmp_path / "short_pairs" / "left"), "--output", str(output), "--params-file", str(yaml)], 1,
         "no stereo pairs"),
    ]
    cases.append(([str(root / "bag"), "--output", str(output), "--params-file", str(yaml), "--scale-range", "1.2-0.8"],
                  2, "expected 0 < MIN <= MAX"))
    variant_yaml = tmp_path / "variant.yaml"
    variant_yaml.write_text("/**:\n  ros__parameters:\n    k: 3\n    refinement_levels: 2\n")
    cases.append(([str(root / "bag"), "--output", str(output), "--params-file", str(variant_yaml)], 2,
                  "no shipped weights"))
    # A recording without a stereo pair: one camera's images only.
    factory = MessageFactory()
    with bag_writer(tmp_path / "mono", "mcap") as writer:
        connection = writer.add_connection("/camera/image_raw", "sensor_msgs/msg/Image", typestore=factory.typestore)
        image = SCENES[0].left
        fields = ImageFields(height=96, width=192, encoding="rgb8", is_bigendian=0, step=192 * 3, data=image.tobytes())
        writer.write(connection, 1, factory.serialize(factory.image(factory.header(1, "camera"), fields)))
    cases.append(([str(tmp_path / "mono"), "--output", str(output), "--params-file", str(yaml)], 1,
                  "no stereo pair to adapt on"))
    for arguments, code, message in cases:
        assert adapt.main([*arguments, "--max-steps", "1", "--no-progress"]) == code, arguments
        assert message in capsys.readouterr().err, arguments
        assert not output.exists() and not list(tmp_path.glob("*.adapt_state.pt"))


def test_sample_bag_tool_reads_one_folder_per_frame(tmp_path):
    """DrivingStereo's layout (<frame>/left.jpg, right.jpg), as ../shared/data/adapt holds it."""
    from stereonet_ros.bag.sample_bag import find_pairs
    for index, scene in enumerate(SCENES[:2]):
        frame = tmp_path / "frames" / f"drive_{index}"
        frame.mkdir(parents=True)
        cv2.imwrite(str(frame / "left.jpg"), scene.left[..., ::-1])
        cv2.imwrite(str(frame / "right.jpg"), scene.right[..., ::-1])
    pairs = find_pairs(tmp_path / "frames")
    assert [name for name, _, _ in pairs] == ["drive_0", "drive_1"]
    assert write_bag(tmp_path / "bag", pairs, CALIBRATION, frames=2, colour=True) == 2
    (tmp_path / "frames" / "drive_1" / "right.jpg").unlink()
    with pytest.raises(ValueError, match="right images missing"):
        find_pairs(tmp_path / "frames")


@pytest.mark.parametrize("weight_average_decay", [0.0, 0.95])
def test_weights_that_go_non_finite_are_not_kept_and_the_best_come_back(weight_average_decay):
    """A bf16 run once went to NaN weights near step 400: such steps are skipped, a NaN held-back
    figure never counts as the best, and the weights return to the best ones. With the moving
    average as the candidate (it skips the skipped steps, so it stays finite) the trained weights'
    own check sends them back."""
    from stereonet_ros.adaptation.loop import Adaptation, AdaptationSettings
    torch.manual_seed(0)
    model = build_stereonet(k=3, refinement_levels=1, max_disparity=63, channels=8)
    pairs = [(f"{index}", scene.left, scene.right) for index, scene in enumerate(SCENES)]
    adaptation = Adaptation(model, pairs, AdaptationSettings(max_steps=12, evaluate_every=4, patience=100,
                                                             lr=5e-4, precision="fp32",
                                                             weight_average_decay=weight_average_decay))

    def poison(step, figures):
        if step == 5:  # as a diverging step would leave them
            with torch.no_grad():
                next(adaptation.model.parameters()).fill_(float("nan"))
    result = adaptation.run(on_progress=poison, resume=False)
    assert result.restores >= 1 and result.skipped_steps >= 1
    assert all(torch.isfinite(p).all() for p in adaptation.model.parameters())
    assert result.skipped_steps == 3  # steps 6-8; back to the best weights at 8, then training again
    poisoned = next(entry for entry in result.history if entry["step"] == 8)
    if not weight_average_decay:
        assert np.isnan(poisoned["teacher_epe_px"]) and result.best_step != 8
    after, before = result.after["teacher_epe_px"], result.before["teacher_epe_px"]
    assert np.isfinite(after) and after < before


def test_the_weights_moving_average_is_what_is_evaluated_kept_and_returned():
    """With weight_average_decay, every step moves the average by (1 - decay) towards the trained
    weights (the first copies them); the held-back figures are the average's, and the weights the
    run ends with reproduce the best figure it recorded."""
    from stereonet_ros.adaptation.loop import Adaptation, AdaptationSettings
    torch.manual_seed(0)
    model = build_stereonet(k=3, refinement_levels=1, max_disparity=63, channels=8)
    pairs = [(f"{index}", scene.left, scene.right) for index, scene in enumerate(SCENES)]
    decay = 0.8
    adaptation = Adaptation(model, pairs, AdaptationSettings(max_steps=12, evaluate_every=3, patience=100,
                                                             lr=5e-4, precision="fp32", weight_average_decay=decay))
    expected = {}

    def follow(step, figures):
        for name, value in adaptation.model.named_parameters():
            value = value.detach().clone()
            expected[name] = value if step == 1 else decay * expected[name] + (1 - decay) * value
    result = adaptation.run(on_progress=follow, resume=False)
    average = dict(adaptation.weight_average.module.named_parameters())
    trained = dict(adaptation.model.named_parameters())  # the best average's, loaded at the end
    assert any(not torch.equal(average[name], value) for name, value in trained.items()) or result.best_step == 12
    for name, value in expected.items():
        torch.testing.assert_close(average[name], value, rtol=1e-5, atol=1e-6)
    assert result.best_step > 0
    best = adaptation.evaluate(adaptation.model)["teacher_epe_px"]
    assert best == pytest.approx(result.after["teacher_epe_px"], rel=1e-5)


def test_band_weight_gradients_train_as_torch_does(monkeypatch):
    """On a CPU in fp32 the adaptation's convolutions take their weight gradients as band products
    (adaptation/conv_backward.py, here wherever they can: conv_backward.pays() says where they do in
    use), in the trained network and its moving average alike; the band products run, and from the
    same start and seed the gradients are torch's own within float rounding, and so are the losses."""
    from torch import nn

    from stereonet_ros.adaptation import conv_backward
    from stereonet_ros.adaptation.loop import Adaptation, AdaptationSettings
    computed = []
    band_product = conv_backward.weight_gradient
    monkeypatch.setattr(conv_backward, "pays", lambda: True)
    monkeypatch.setattr(conv_backward, "weight_gradient",
                        lambda *args, **kwargs: computed.append(1) or band_product(*args, **kwargs))
    pairs = [(f"{index}", scene.left, scene.right) for index, scene in enumerate(SCENES)]
    runs = {}
    for band in (False, True):
        torch.manual_seed(0)
        model = build_stereonet(k=3, refinement_levels=1, max_disparity=63, channels=8)
        runs[band] = Adaptation(model, pairs, AdaptationSettings(max_steps=4, evaluate_every=100, lr=5e-4,
                                                                 precision="fp32", band_gradients=band))
    swapped = [type(m) is conv_backward.BandGradientConv2d for m in runs[True].model.modules()]
    assert any(swapped) and not any(type(m) is conv_backward.BandGradientConv2d for m in runs[False].model.modules())
    assert [type(m) for m in runs[True].candidate.modules() if isinstance(m, nn.Conv2d)] == \
        [type(m) for m in runs[True].model.modules() if isinstance(m, nn.Conv2d)]
    first = {band: run.train_step() for band, run in runs.items()}  # from the same weights and crops
    assert computed  # band products ran (for the maps of MIN_PIXELS or more)
    assert first[True] == pytest.approx(first[False], rel=1e-5)
    for (name, ours), (_, theirs) in zip(runs[True].model.named_parameters(), runs[False].model.named_parameters()):
        scale = float(theirs.grad.abs().max())
        torch.testing.assert_close(ours.grad, theirs.grad, rtol=1e-3, atol=1e-4 * scale + 1e-9, msg=name)
    later = {band: [run.train_step() for _ in range(3)] for band, run in runs.items()}
    np.testing.assert_allclose(later[True], later[False], rtol=1e-3)


def test_the_default_teacher_cache_honours_xdg_cache_home(monkeypatch, tmp_path):
    """Without a cache given, the adaptation's teacher labels go to
    $XDG_CACHE_HOME/stereonet_ros/teacher (~/.cache by default): the held-back frame's at once."""
    from stereonet_ros.adaptation.loop import Adaptation, AdaptationSettings
    monkeypatch.delenv("STEREONET_TEACHER_CACHE", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    model = build_stereonet(k=3, refinement_levels=1, max_disparity=63, channels=8)
    pairs = [(f"{index}", scene.left, scene.right) for index, scene in enumerate(SCENES[:4])]
    adaptation = Adaptation(model, pairs, AdaptationSettings(precision="fp32"))
    folder = tmp_path / "xdg" / "stereonet_ros" / "teacher"
    assert adaptation.cache.folder == folder and len(list(folder.glob("*.npy"))) == 1


def test_a_hint_aware_network_adapts_with_half_the_teachers_pixels_as_hints():
    """The guide's hint-aware network adapts as it is served: each crop carries a random half of
    the teacher's pixels as hints (the loss on the other half), the held-back frames a fixed half,
    judged on the rest; the hint weights learn."""
    from stereonet_ros.adaptation.loop import Adaptation, AdaptationSettings
    torch.manual_seed(0)
    model = build_stereonet(k=3, refinement_levels=1, max_disparity=63, channels=8, hints=1)
    pairs = [(f"{index}", scene.left, scene.right) for index, scene in enumerate(SCENES)]
    settings = AdaptationSettings(max_steps=6, evaluate_every=3, patience=100, lr=5e-4, precision="fp32",
                                  teacher=MatcherSettings(max_disparity=64))
    adaptation = Adaptation(model, pairs, settings)
    for sample in adaptation.held:
        hinted, judged = torch.isfinite(sample["hints"]), torch.isfinite(sample["disparity"])
        assert hinted.any() and judged.any() and not (hinted & judged).any()
    drawn = [adaptation.samples[index] for index in range(10)]
    assert sum(bool(torch.isfinite(sample["hints"]).any()) for sample in drawn) >= 5
    assert all(not (torch.isfinite(s["hints"]) & torch.isfinite(s["disparity"])).any() for s in drawn)
    result = adaptation.run(resume=False)
    assert result.steps == 6 and np.isfinite(result.after["teacher_epe_px"])
    assert adaptation.model.refinements[0].hint_input.weight.abs().sum() > 0
