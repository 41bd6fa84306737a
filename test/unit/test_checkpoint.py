import collections
import os

import pytest
import torch

from stereonet_ros import __version__
from stereonet_ros.core.checkpoint import (
    CheckpointError,
    load_checkpoint,
    resolve_weights,
    save_checkpoint,
    shipped_weights_path,
)
from stereonet_ros.core.model import build_stereonet


def small_model(k=3, levels=2):
    torch.manual_seed(1)
    return build_stereonet(k=k, refinement_levels=levels, max_disparity=63, channels=8).eval()


def test_round_trip_gives_identical_outputs(tmp_path):
    model = small_model()
    path = save_checkpoint(tmp_path / "net.pt", model, metadata={"iterations": 12, "data": "unit test"})
    checkpoint = load_checkpoint(path, expected={"k": 3, "refinement_levels": 2})
    assert checkpoint.config == model.config
    assert checkpoint.metadata["iterations"] == 12 and checkpoint.metadata["package_version"] == __version__
    restored = checkpoint.build_model()
    left, right = torch.randn(2, 1, 3, 32, 40)
    with torch.no_grad():
        assert torch.equal(model(left, right)["disparity"], restored(left, right)["disparity"])
    assert not list(tmp_path.glob(".*.tmp")), "temporary file left behind"


def test_mismatched_variant_is_refused_naming_both(tmp_path):
    path = save_checkpoint(tmp_path / "net.pt", small_model(k=3, levels=2))
    with pytest.raises(CheckpointError, match=r"refinement_levels=2 but refinement_levels=3 was requested"):
        load_checkpoint(path, expected={"k": 3, "refinement_levels": 3})
    with pytest.raises(CheckpointError, match=r"k=3 but k=4"):
        load_checkpoint(path, expected={"k": 4})


def test_search_range_may_differ_from_training(tmp_path):
    path = save_checkpoint(tmp_path / "net.pt", small_model())
    model = load_checkpoint(path).build_model(max_disparity=127)
    assert model.config.max_disparity == 127 and model.config.num_candidates == 16


class Payload:
    def __reduce__(self):
        return (os.system, ("echo pwned > /dev/null",))


def test_pickled_code_is_refused_not_executed(tmp_path):
    path = tmp_path / "evil.pt"
    torch.save({"format": "stereonet_ros.checkpoint", "payload": Payload()}, path)
    with pytest.raises(CheckpointError, match="arbitrary code"):
        load_checkpoint(path)


def test_foreign_truncated_and_missing_files(tmp_path):
    foreign = tmp_path / "foreign.pt"
    torch.save(collections.OrderedDict(weight=torch.zeros(3)), foreign)
    with pytest.raises(CheckpointError, match="not a stereonet_ros checkpoint"):
        load_checkpoint(foreign)
    good = save_checkpoint(tmp_path / "good.pt", small_model())
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(CheckpointError, match="not a readable torch checkpoint"):
        load_checkpoint(truncated)
    with pytest.raises(CheckpointError, match="not found"):
        load_checkpoint(tmp_path / "absent.pt")


def test_wrong_weights_for_config_are_reported(tmp_path):
    path = save_checkpoint(tmp_path / "net.pt", small_model())
    payload = torch.load(path, weights_only=True)
    payload["config"]["channels"] = 16  # config says 16, tensors are for 8
    torch.save(payload, path)
    with pytest.raises(CheckpointError, match="weights do not fit"):
        load_checkpoint(path).build_model()


def test_weights_resolution():
    assert shipped_weights_path(k=3, refinement_levels=3).name == "stereonet_k3_multi.pt"
    assert shipped_weights_path(k=4, refinement_levels=1).name == "stereonet_k4_single.pt"
    assert str(resolve_weights("/some/file.pt", k=3, refinement_levels=3)) == "/some/file.pt"
    if not shipped_weights_path(k=3, refinement_levels=2).exists():
        with pytest.raises(CheckpointError, match="no shipped weights for k=3, refinement_levels=2"):
            resolve_weights("", k=3, refinement_levels=2)


@pytest.mark.parametrize("k,levels", [(3, 3), (3, 1), (4, 1), (4, 4)], ids=["k3_multi", "k3_single", "k4_single",
                                                                            "k4_multi"])
def test_each_paper_variant_ships_compact_measured_weights(k, levels):
    """The node and the replay find every paper variant's weights from k and refinement_levels alone,
    and each file says what it was trained on and how well it does (the model card's figures)."""
    path = resolve_weights("", k=k, refinement_levels=levels)
    assert path.stat().st_size < 5 * 2 ** 20, "shipped weights should stay a few MB"
    checkpoint = load_checkpoint(path, expected={"k": k, "refinement_levels": levels})
    checkpoint.build_model()  # every tensor fits the variant
    metadata = checkpoint.metadata
    assert metadata["iterations"] > 0 and metadata["training_command"].startswith("stereonet_train")
    metrics = metadata["metrics"]
    for key in ("synthetic_test_epe_px", "subpixel_precision_px", "shared_real_epe_px", "sgbm_shared_real_epe_px"):
        assert 0 < metrics[key] < 100, key
