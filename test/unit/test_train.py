"""The trainer: loss falls, exact resume, two-process DDP with gloo, fine-tuning from a checkpoint,
batches of pairs of different sizes, torch.compile and channels-last against eager."""

from __future__ import annotations

import contextlib
import csv
import os
import pathlib
import shutil
import signal
import subprocess
import sys

import cv2
import numpy as np
import pytest
import torch

from stereonet_ros.core.checkpoint import load_checkpoint, save_checkpoint
from stereonet_ros.core.model import build_stereonet
from stereonet_ros.data.synthetic import SceneConfig, generate_pair
from stereonet_ros.training.train import data as train_data
from stereonet_ros.training.train import main as train
from stereonet_ros.training.train import options as train_options
from stereonet_ros.training.train import steps
from stereonet_ros.training.train import surgery as train_surgery
from stereonet_ros.training.train.runtime import setup_runtime
from stereonet_ros.training.train.trainer import Trainer, make_optimizer

REPO = pathlib.Path(__file__).resolve().parents[2]
TINY = ["--k", "3", "--refinement-levels", "1", "--channels", "8", "--max-disparity", "31", "--workers", "0",
        "--no-progress", "--validation-size", "1", "--threads", "1"]


def log_rows(out):
    with open(out / "log.csv") as handle:
        return list(csv.DictReader(handle))


def one_pair_folder(tmp_path):
    pair = generate_pair(3, SceneConfig(height=48, width=96, max_disparity=24))
    for folder in ("left", "right", "disparity"):
        (tmp_path / "data" / folder).mkdir(parents=True)
    cv2.imwrite(str(tmp_path / "data" / "left" / "a.png"), pair.left[..., ::-1])
    cv2.imwrite(str(tmp_path / "data" / "right" / "a.png"), pair.right[..., ::-1])
    np.save(tmp_path / "data" / "disparity" / "a.npy", pair.disparity_left)
    return tmp_path / "data"


def test_loss_falls_on_a_fixed_batch(tmp_path):
    out = tmp_path / "run"
    assert train.main(["--out", str(out), "--data", "folder", "--data-root", str(one_pair_folder(tmp_path)),
                       "--steps", "80", "--log-every", "10", "--validate-every", "1000", "--precision", "fp32",
                       *TINY]) == 0
    losses = [float(row["loss"]) for row in log_rows(out)]
    assert len(losses) == 8
    assert losses[-1] < 0.6 * losses[0], losses
    checkpoint = load_checkpoint(out / "model.pt", expected={"k": 3, "refinement_levels": 1})
    assert checkpoint.metadata["iterations"] == 80 and checkpoint.metadata["data"] == "folder"


@pytest.mark.parametrize("average", [[], ["--ema-decay", "0.8"]], ids=["weights", "moving-average"])
def test_resume_reproduces_the_uninterrupted_run(tmp_path, average):
    common = ["--synthetic-size", "32x64", "--synthetic-max-disparity", "20", "--checkpoint-every", "6",
              "--validate-every", "1000", "--log-every", "3", "--precision", "bf16", "--optimizer", "adamw",
              *average, *TINY]
    straight, interrupted = tmp_path / "straight", tmp_path / "interrupted"
    assert train.main(["--out", str(straight), "--steps", "12", *common]) == 0
    assert train.main(["--out", str(interrupted), "--steps", "6", *common]) == 0
    # The recipe comes back from the state file: the resumed command need not repeat it.
    resumed = ["--out", str(interrupted), "--steps", "12", "--resume", str(interrupted / "train_state.pt")]
    assert train.main(resumed) == 0
    a = load_checkpoint(straight / "model.pt").state_dict
    b = load_checkpoint(interrupted / "model.pt").state_dict
    assert a.keys() == b.keys()
    assert all(torch.equal(a[key], b[key]) for key in a), "resumed run diverged from the uninterrupted one"
    assert [row["loss"] for row in log_rows(straight)] == [row["loss"] for row in log_rows(interrupted)]


def test_two_process_ddp_with_gloo_ends_with_identical_weights(tmp_path):
    out = tmp_path / "ddp"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MASTER_ADDR": "127.0.0.1"}
    result = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
                             "-m", "stereonet_ros.training.train", "--out", str(out), "--steps", "4",
                             "--synthetic-size", "32x64",
                             "--synthetic-max-disparity", "20", "--checkpoint-every", "4", "--validate-every", "1000",
                             "--report-rank-checksums", *TINY], cwd=REPO, env=env, capture_output=True, text=True,
                            timeout=300)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert "2 process(es)" in result.stdout
    checksums = (out / "rank_checksums.txt").read_text().splitlines()
    assert len(checksums) == 2 and checksums[0] == checksums[1], checksums
    assert load_checkpoint(out / "model.pt").metadata["iterations"] == 4


def test_world_size_1_without_a_rendezvous_trains_in_one_process(tmp_path):
    """WORLD_SIZE=1 alone (some launchers set it, no MASTER_ADDR/PORT or RANK): one process trains."""
    out = tmp_path / "one"
    env = {key: value for key, value in os.environ.items()
           if key not in ("MASTER_ADDR", "MASTER_PORT", "RANK", "LOCAL_RANK")}
    env.update(WORLD_SIZE="1", OMP_NUM_THREADS="1")
    result = subprocess.run([sys.executable, "-m", "stereonet_ros.training.train", "--out", str(out), "--steps", "2",
                             "--synthetic-size", "32x64", "--synthetic-max-disparity", "20", "--checkpoint-every", "2",
                             "--validate-every", "1000", *TINY], cwd=REPO, env=env, capture_output=True, text=True,
                            timeout=300)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert "1 process(es)" in result.stdout
    assert load_checkpoint(out / "model.pt").metadata["iterations"] == 2


@pytest.mark.parametrize(("world", "message"), [("2", "MASTER_ADDR, MASTER_PORT, RANK are not set"),
                                                 ("two", "whole number"), ("0", "whole number")])
def test_world_size_without_what_a_group_needs_is_one_clear_error(tmp_path, monkeypatch, capsys, world, message):
    for name in ("MASTER_ADDR", "MASTER_PORT", "RANK", "LOCAL_RANK"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("WORLD_SIZE", world)
    assert train.main(["--out", str(tmp_path / "run"), "--steps", "1", *TINY]) == 2
    error = capsys.readouterr().err
    assert error.startswith("stereonet_train: error: WORLD_SIZE=") and message in error, error
    assert not (tmp_path / "run" / "model.pt").exists()


def _kill_left_over(process: subprocess.Popen, pid_files: list[pathlib.Path]) -> None:
    """Ends torchrun and its ranks, whatever state they are in: torchrun forwards SIGTERM to its ranks,
    and a rank it left behind (its own session) is killed by the pid it wrote."""
    if process.poll() is None:
        process.terminate()
        try:
            process.wait(timeout=30)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()
    for pid_file in pid_files:
        with contextlib.suppress(FileNotFoundError, ValueError, ProcessLookupError):
            os.kill(int(pid_file.read_text()), signal.SIGKILL)


def test_ddp_ranks_stop_together_when_one_rank_runs_out_of_time_first(tmp_path):
    """Rank 1's --time-limit (a few microseconds) runs out after its first step; rank 0 has none.
    Both must stop at that step, with one checkpoint, instead of meeting in different collectives."""
    out = tmp_path / "ddp"
    launcher = tmp_path / "one_rank_out_of_time.py"
    launcher.write_text(
        "import os, pathlib, sys\n"
        "from stereonet_ros.training.train import main as train\n"
        f"pathlib.Path({str(tmp_path)!r}, 'rank' + os.environ['RANK'] + '.pid').write_text(str(os.getpid()))\n"
        "limit = '0.000001' if os.environ['RANK'] == '1' else '0'\n"
        f"sys.exit(train.main(['--out', {str(out)!r}, '--steps', '1000', '--time-limit', limit,\n"
        "    '--synthetic-size', '32x64', '--synthetic-max-disparity', '20', '--checkpoint-every', '1000',\n"
        f"    '--validate-every', '1000', '--report-rank-checksums', *{TINY!r}]))\n")
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MASTER_ADDR": "127.0.0.1", "PYTHONPATH": str(REPO)}
    log = tmp_path / "torchrun.log"
    with open(log, "w") as output:  # a file, not a pipe: a left-over rank cannot block the reading
        process = subprocess.Popen([sys.executable, "-m", "torch.distributed.run", "--standalone",
                                    "--nproc_per_node", "2", str(launcher)], cwd=REPO, env=env, stdout=output,
                                   stderr=subprocess.STDOUT)
        try:
            returncode = process.wait(timeout=120)  # mismatched collectives hang: this ends the test
        finally:
            _kill_left_over(process, [tmp_path / f"rank{rank}.pid" for rank in (0, 1)])
    assert returncode == 0, log.read_text()[-4000:]
    state = torch.load(out / "train_state.pt", map_location="cpu", weights_only=True)
    assert state["step"] == 1 and load_checkpoint(out / "model.pt").metadata["iterations"] == 1
    checksums = (out / "rank_checksums.txt").read_text().splitlines()
    assert len(checksums) == 2 and checksums[0] == checksums[1], checksums  # the same step's weights
    assert [int(row["step"]) for row in log_rows(out)] == [1]


def test_finetune_starts_from_a_checkpoint(tmp_path):
    base = tmp_path / "base"
    common = ["--synthetic-size", "32x64", "--synthetic-max-disparity", "20", "--validate-every", "1000",
              "--precision", "fp32", *TINY]
    assert train.main(["--out", str(base), "--steps", "2", *common]) == 0
    tuned = tmp_path / "tuned"
    assert train.main(["--out", str(tuned), "--steps", "1", "--finetune", str(base / "model.pt"), "--data", "folder",
                       "--data-root", str(one_pair_folder(tmp_path)), *common]) == 0
    before = load_checkpoint(base / "model.pt").state_dict
    after = load_checkpoint(tuned / "model.pt").state_dict
    # One step from the base weights: close to them, far from a fresh initialisation.
    weights = [k for k in before if "running_" not in k and "num_batches" not in k]
    drift = max(float((before[k] - after[k]).abs().max()) for k in weights)
    assert 0 < drift < 0.1


def test_frozen_batchnorm_keeps_running_statistics_while_weights_learn(tmp_path):
    common = ["--synthetic-size", "32x64", "--synthetic-max-disparity", "20", "--validate-every", "1000",
              "--checkpoint-every", "2", "--precision", "fp32", *TINY]
    runs = {}
    for name, freeze in (("frozen", "2"), ("never", "-1")):
        out = tmp_path / name
        assert train.main(["--out", str(out), "--steps", "2", "--freeze-bn-after", freeze, *common]) == 0
        early = load_checkpoint(out / "model.pt").state_dict
        assert train.main(["--out", str(out), "--steps", "4", "--freeze-bn-after", freeze,
                           "--resume", str(out / "train_state.pt"), *common]) == 0
        runs[name] = (early, load_checkpoint(out / "model.pt").state_dict)
    early, late = runs["frozen"]
    statistics = [k for k in early if k.endswith(("running_mean", "running_var"))]
    learned = [k for k in early if k.endswith(".weight")]
    assert statistics and all(torch.equal(early[k], late[k]) for k in statistics)
    assert any(not torch.equal(early[k], late[k]) for k in learned)
    early, late = runs["never"]
    assert any(not torch.equal(early[k], late[k]) for k in statistics)


def test_init_from_another_variant_copies_the_shared_layers():
    from stereonet_ros.core.model import StereoNet, StereoNetConfig
    source = StereoNet(StereoNetConfig(k=3, refinement_levels=3, channels=8, max_disparity=31))
    target = StereoNet(StereoNetConfig(k=4, refinement_levels=1, channels=8, max_disparity=63))
    fresh = train_surgery.initialise_from_other_variant(target, source.config, source.state_dict())
    copied = target.state_dict()
    assert all(name.startswith("features.downsample.3.") for name in fresh) and fresh
    for name in ("features.downsample.2.weight", "features.residual.5.body.0.weight", "cost_filter.layers.12.weight"):
        assert torch.equal(copied[name], source.state_dict()[name])
    # The single full-resolution refinement comes from the source's full-resolution one (the last).
    assert torch.equal(copied["refinements.0.output.weight"], source.state_dict()["refinements.2.output.weight"])


def test_fresh_refinement_networks_leave_torchs_global_generator_alone():
    """--reinit-refinement draws the refinement's weights from a generator of its own: the same
    fresh weights in every run (and on every rank), and torch's global generator untouched."""
    models = [build_stereonet(k=3, refinement_levels=2, channels=8, max_disparity=31) for _ in range(2)]
    original = {name: value.clone() for name, value in models[0].state_dict().items()}
    torch.manual_seed(5)
    state = torch.get_rng_state()
    for model in models:
        train_surgery.reinitialise_refinement(model)
    assert torch.equal(torch.get_rng_state(), state)
    fresh, again = models[0].state_dict(), models[1].state_dict()
    assert all(torch.equal(fresh[name], again[name]) for name in fresh if name.startswith("refinements."))
    assert all(torch.equal(fresh[name], original[name]) for name in fresh if not name.startswith("refinements."))
    convolution = "refinements.1.output.weight"
    assert not torch.equal(fresh[convolution], original[convolution])
    statistics = [name for name in fresh if name.startswith("refinements.") and name.endswith("running_var")]
    assert statistics and all(torch.equal(fresh[name], torch.ones_like(fresh[name])) for name in statistics)


def test_synthetic_scene_options_reach_the_generator():
    from stereonet_ros.core.model import StereoNetConfig
    args = train_options.parse_settings(["--out", "unused", "--synthetic-surfaces", "2-12",
                                            "--synthetic-textures", "natural,natural,noise"])
    dataset = train_data.make_dataset(args, StereoNetConfig(max_disparity=96))
    assert (dataset.config.min_surfaces, dataset.config.max_surfaces) == (2, 12)
    assert dataset.config.texture_kinds == ("natural", "natural", "noise")
    assert dataset.config.max_disparity == 0.9 * 96
    for bad in (["--synthetic-surfaces", "9-3"], ["--synthetic-textures", "marble"]):
        with pytest.raises(steps.TrainingError, match="synthetic"):
            train_data.make_dataset(train_options.parse_settings(["--out", "unused", *bad]), StereoNetConfig())


def test_auto_precision_uses_bf16_only_where_the_cpu_has_it_natively():
    from stereonet_ros.core.predictor import native_bf16_cpu
    chosen = steps.autocast_dtype("auto", torch.device("cpu"))
    assert chosen == (torch.bfloat16 if native_bf16_cpu() else None)  # None: plain fp32, no autocast
    assert steps.autocast_dtype("bf16", torch.device("cpu")) == torch.bfloat16
    with pytest.raises(steps.TrainingError, match="fp16 needs CUDA"):
        steps.autocast_dtype("fp16", torch.device("cpu"))


def _write_pairs_csv(root: pathlib.Path, count: int = 2) -> None:
    """A pairs.csv folder as ../shared/data/train lays it out: generated scenes saved as real
    benchmarks store them (views as PNG, left and right ground truth as uint8 PNG of d x 4)."""
    rows = ["benchmark,scene,left,right,disp_left,width,height,gt_format,disp_scale,source_repo"]
    for index in range(count):
        pair = generate_pair(index, SceneConfig(height=48, width=96, max_disparity=20.0))
        scene = root / "middlebury2006" / "ThirdSize" / f"s{index}"
        scene.mkdir(parents=True)
        cv2.imwrite(str(scene / "view1.png"), pair.left[..., ::-1])
        cv2.imwrite(str(scene / "view5.png"), pair.right[..., ::-1])
        for name, disparity in (("disp1.png", pair.disparity_left), ("disp5.png", pair.disparity_right)):
            cv2.imwrite(str(scene / name), np.clip(np.round(disparity * 4), 1, 255).astype(np.uint8))
        folder = f"middlebury2006/ThirdSize/s{index}"
        rows.append(f"middlebury2006,s{index},{folder}/view1.png,{folder}/view5.png,{folder}/disp1.png,96,48,"
                    f"\"uint8 png, 0=unknown\",disparity=value/4,test")
    (root / "pairs.csv").write_text("\n".join(rows) + "\n")


def test_mixed_real_and_generated_recipe_trains_and_logs_every_level(tmp_path):
    """The campaign's recipe in seconds: real pairs (pairs.csv) mixed with generated scenes, scale
    and photometric augmentation, AdamW, refinement started afresh, per-level validation."""
    data = tmp_path / "train"
    _write_pairs_csv(data)
    start = tmp_path / "start.pt"
    torch.manual_seed(0)
    save_checkpoint(start, build_stereonet(k=3, refinement_levels=3, max_disparity=31, channels=8))
    out = tmp_path / "run"
    assert train.main(["--out", str(out), "--finetune", str(start), "--data", "pairs_csv", "--data-root", str(data),
                       "--synthetic-fraction", "0.5", "--scale-range", "0.8-1.25", "--crop", "32x64",
                       "--max-disparity", "31", "--channels", "8", "--optimizer", "adamw", "--lr", "1e-3",
                       "--reinit-refinement", "--steps", "6", "--validate-every", "6", "--checkpoint-every", "6",
                       "--log-every", "3", "--workers", "0", "--no-progress"]) == 0
    rows = list(csv.DictReader(open(out / "log.csv")))
    levels = [float(v) for v in rows[-1]["val_level_epe_px"].split("/")]
    assert len(levels) == 4 and all(np.isfinite(levels))  # coarse + three refinement levels
    assert load_checkpoint(out / "model.pt").metadata["iterations"] == 6


def test_mixed_dataset_is_deterministic_and_mixes_as_asked(tmp_path):
    from stereonet_ros.data.datasets import MixedStereo, SyntheticStereo
    from stereonet_ros.data.readers import open_dataset
    _write_pairs_csv(tmp_path)
    real = open_dataset("pairs_csv", tmp_path, cache=True)
    synthetic = SyntheticStereo(length=1000, config=SceneConfig(height=32, width=64, max_disparity=10.0))
    mixed = MixedStereo(real=real, synthetic=synthetic, real_fraction=0.75, seed=3, scale_range=(0.8, 1.25),
                        min_size=(32, 64))
    names = [mixed[i]["name"] for i in range(200)]
    share = sum(name.startswith("train/") for name in names) / len(names)
    assert 0.6 < share < 0.9
    again = mixed[7]
    assert again["name"] == names[7] and torch.equal(again["left"], mixed[7]["left"])
    assert all(mixed[i]["left"].shape[-2] >= 32 and mixed[i]["left"].shape[-1] >= 64 for i in range(20))


def test_mixed_dataset_crops_before_the_photometric_change_as_the_trainer_would(tmp_path):
    from stereonet_ros.data.datasets import MixedStereo
    from stereonet_ros.data.readers import open_dataset
    _write_pairs_csv(tmp_path)
    real = open_dataset("pairs_csv", tmp_path, cache=True)
    kwargs = dict(real=real, synthetic=None, real_fraction=1.0, seed=5, scale_range=(0.8, 1.25), min_size=(16, 40))
    whole, cropped = MixedStereo(**kwargs), MixedStereo(**kwargs, crop=True)
    found = 0
    for index in range(12):
        full, cut = whole[index], cropped[index]
        assert cut["left"].shape[-2:] == cut["right"].shape[-2:] == cut["disparity"].shape[-2:] == (16, 40)
        assert cut["name"] == full["name"]
        # The scale is drawn before the crop: the crop's disparity is a window of the whole sample's.
        target, window = (torch.nan_to_num(sample["disparity"][0], nan=-1.0) for sample in (full, cut))
        windows = target.unfold(0, 16, 1).unfold(1, 40, 1)
        matches = (windows == window).flatten(2).all(-1).nonzero()
        assert len(matches) >= 1, index
        # The same view there, changed photometrically on its own: alike (gain, gamma, noise), not equal.
        def likeness(y: int, x: int) -> float:
            there = full["left"][:, y:y + 16, x:x + 40]
            return float(torch.corrcoef(torch.stack([cut["left"].flatten(), there.flatten()]))[0, 1])
        y, x = max(((int(a), int(b)) for a, b in matches), key=lambda place: likeness(*place))
        assert likeness(y, x) > 0.9 and not torch.equal(cut["left"], full["left"][:, y:y + 16, x:x + 40])
        found += (y, x) != (0, 0)
    assert found >= 6  # the windows are spread over the frame, not all at its corner
    with_crop = MixedStereo(**kwargs, crop=True)
    assert torch.equal(with_crop[3]["left"], cropped[3]["left"])  # deterministic by index


def _write_unlabelled(root: pathlib.Path) -> pathlib.Path:
    pair = generate_pair(9, SceneConfig(height=48, width=96, max_disparity=20.0))
    (root / "unlabelled" / "u0").mkdir(parents=True)
    cv2.imwrite(str(root / "unlabelled" / "u0" / "im0.png"), pair.left[..., ::-1])
    cv2.imwrite(str(root / "unlabelled" / "u0" / "im1.png"), pair.right[..., ::-1])
    return root / "unlabelled"


def test_mixed_dataset_draws_unlabelled_pairs_with_one_photometric_change(tmp_path):
    from stereonet_ros.data.datasets import MixedStereo
    from stereonet_ros.data.readers import open_dataset
    _write_pairs_csv(tmp_path)
    real = open_dataset("pairs_csv", tmp_path, cache=True)
    unlabelled = open_dataset("unlabelled", _write_unlabelled(tmp_path))
    plain = MixedStereo(real=real, synthetic=None, real_fraction=1.0, seed=3)
    mixed = MixedStereo(real=real, synthetic=None, real_fraction=1.0, seed=3, unlabelled=unlabelled,
                        unlabelled_fraction=0.4)
    samples = [mixed[i] for i in range(100)]
    drawn = [s for s in samples if not s["labelled"]]
    assert 0.25 < len(drawn) / len(samples) < 0.55
    assert all(s["name"] == "unlabelled/u0" and torch.isnan(s["disparity"]).all() for s in drawn)
    original = unlabelled[0]
    # One gain/gamma for both views: their brightness relation is the original one.
    for sample in drawn[:5]:
        ratio = [float(sample[v].mean() - original[v].mean()) for v in ("left", "right")]
        assert abs(ratio[0] - ratio[1]) < 0.02, ratio
    assert all(s["labelled"] for s in (plain[i] for i in range(10)))
    with pytest.raises(ValueError, match="unlabelled_fraction"):
        MixedStereo(real=real, synthetic=None, real_fraction=1.0, unlabelled_fraction=0.2)


def test_teacher_weights_draw_the_weighted_pairs_that_much_more_often(tmp_path):
    import types

    from stereonet_ros.data.datasets import MixedStereo
    from stereonet_ros.data.readers import open_dataset
    _write_pairs_csv(tmp_path, count=3)
    pairs = open_dataset("pairs_csv", tmp_path, cache=True)  # three pairs standing in for the teacher's
    names = [found.name for found in pairs.files]
    weights = train_data.teacher_sampling_weights([f"{names[0]}=4", f"{names[1]}|{names[0]}=0"], pairs)
    assert weights == [4.0, 0.0, 1.0]  # the first matching entry counts; an unmatched pair keeps 1
    mixed = MixedStereo(real=pairs, synthetic=None, real_fraction=1.0, seed=2, teacher=pairs, teacher_fraction=1.0,
                        teacher_weights=weights)
    drawn = [mixed[i]["name"] for i in range(300)]
    assert names[1] not in drawn
    assert 0.7 < drawn.count(names[0]) / len(drawn) < 0.9  # 4 of 5
    uniform = MixedStereo(real=pairs, synthetic=None, real_fraction=1.0, seed=2, teacher=pairs, teacher_fraction=1.0)
    assert 0.2 < [uniform[i]["name"] for i in range(300)].count(names[1]) / 300 < 0.47
    assert train_data.teacher_sampling_weights([], pairs) is None
    for entries, message in (([f"{names[0]}=x"], "REGEX=WEIGHT"), (["=2"], "REGEX=WEIGHT"),
                             (["nothing_has_this=2"], "no teacher pair"), (["[=2"], "REGEX=WEIGHT"),
                             ([".=0"], "weight 0")):
        with pytest.raises(steps.TrainingError, match=message):
            train_data.teacher_sampling_weights(entries, pairs)
    with pytest.raises(ValueError, match="teacher_weights"):
        MixedStereo(real=pairs, synthetic=None, real_fraction=1.0, teacher=pairs, teacher_fraction=0.5,
                    teacher_weights=[1.0, 1.0])
    args = train_options.parse_settings(["--out", "x", "--data", "pairs_csv", "--data-root", str(tmp_path),
                                            "--teacher-weight", ".=2", "--precision", "fp32", *TINY])
    with pytest.raises(steps.TrainingError, match="needs --teacher-data"):
        train_data.make_dataset(args, types.SimpleNamespace(max_disparity=31, k=3))


def test_refinement_networks_learn_at_their_own_share_of_the_rate(tmp_path):
    model = build_stereonet(k=3, refinement_levels=2, channels=8, max_disparity=31)
    parse = train_options.parse_settings
    plain = parse(["--out", "x", "--optimizer", "adamw", "--lr", "1e-3"])
    optimizer, _ = make_optimizer(plain, model)
    assert len(optimizer.param_groups) == 1
    scaled = parse(["--out", "x", "--optimizer", "adamw", "--lr", "1e-3", "--refinement-lr-scale", "0.25",
                    "--lr-half-life", "1"])
    optimizer, scheduler = make_optimizer(scaled, model)
    coarse, refinement = optimizer.param_groups
    assert {id(p) for p in refinement["params"]} == {id(p) for p in model.refinements.parameters()}
    assert len(coarse["params"]) + len(refinement["params"]) == len(list(model.parameters()))
    assert (coarse["lr"], refinement["lr"]) == pytest.approx((1e-3, 2.5e-4))
    optimizer.step()
    scheduler.step()  # the schedule halves both rates alike
    assert [group["lr"] for group in optimizer.param_groups] == pytest.approx([5e-4, 1.25e-4])
    with pytest.raises(steps.TrainingError, match="refinement-lr-scale"):
        make_optimizer(parse(["--out", "x", "--refinement-lr-scale", "0"]), model)
    # A run with it trains, and its state resumes into the same two groups.
    out = tmp_path / "run"
    common = ["--synthetic-size", "32x64", "--synthetic-max-disparity", "20", "--validate-every", "1000",
              "--log-every", "1", "--checkpoint-every", "2", "--precision", "fp32", "--optimizer", "adamw", *TINY]
    assert train.main(["--out", str(out), "--steps", "2", "--refinement-lr-scale", "0.1", *common]) == 0
    assert train.main(["--out", str(out), "--steps", "3", "--resume", str(out / "train_state.pt")]) == 0
    state = torch.load(out / "train_state.pt", map_location="cpu", weights_only=True)
    assert [group["lr"] / state["optimizer"]["param_groups"][0]["lr"]
            for group in state["optimizer"]["param_groups"]] == pytest.approx([1.0, 0.1])


def test_self_supervised_term_trains_on_unlabelled_pairs(tmp_path):
    from stereonet_ros.data.readers import open_dataset
    _write_pairs_csv(tmp_path)
    out = tmp_path / "run"
    assert train.main(["--out", str(out), "--data", "pairs_csv", "--data-root", str(tmp_path), "--steps", "6",
                       "--unlabelled-root", str(_write_unlabelled(tmp_path)), "--unlabelled-fraction", "0.5",
                       "--crop", "48x96", "--log-every", "1", "--validate-every", "1000", "--precision", "fp32",
                       *TINY]) == 0
    losses = [float(row["loss"]) for row in log_rows(out)]
    assert len(losses) == 6 and all(np.isfinite(losses)) and all(loss > 0 for loss in losses)
    # A step on an unlabelled pair alone: no ground truth, so its whole loss is the photometric term.
    unlabelled_only = [{**open_dataset("unlabelled", tmp_path / "unlabelled")[0], "labelled": torch.tensor(False)}]
    for weight, positive in (("1.0", True), ("0", False)):
        args = train_options.parse_settings(["--out", str(tmp_path / "step"), "--data", "pairs_csv",
                                                "--data-root", str(tmp_path), "--crop", "48x96",
                                                "--self-supervised-weight", weight, "--precision", "fp32", *TINY])
        loss = Trainer(args, setup_runtime()).train_step(unlabelled_only)
        assert (loss > 0) == positive, (weight, loss)
    assert train.main(["--out", str(tmp_path / "bad"), "--data", "pairs_csv", "--data-root", str(tmp_path),
                       "--unlabelled-fraction", "0.5", *TINY]) == 2


def test_resume_with_a_new_learning_rate_scales_the_schedule_from_where_it_is(tmp_path):
    out = tmp_path / "run"
    common = ["--synthetic-size", "32x64", "--synthetic-max-disparity", "20", "--validate-every", "1000",
              "--log-every", "1", "--precision", "fp32", "--optimizer", "adamw", "--lr-half-life", "2", *TINY]
    assert train.main(["--out", str(out), "--steps", "2", "--lr", "1e-3", *common]) == 0
    assert train.main(["--out", str(out), "--steps", "4", "--resume", str(out / "train_state.pt"),
                       "--lr", "1e-4", "--lr-half-life", "1"]) == 0
    rates = [float(row["lr"]) for row in log_rows(out)]
    # 1e-3 halving every 2 steps, then a tenth of where it was, halving every step.
    assert rates == pytest.approx([1e-3 * 0.5 ** 0.5, 1e-3 * 0.5, 1e-4 * 0.25, 1e-4 * 0.125], rel=1e-3)


def test_a_resume_that_repeats_teacher_data_does_not_count_each_source_twice(tmp_path):
    state = tmp_path / "train_state.pt"
    sources = ["unlabelled:/data/unlabelled", "sequences:/data/sequences"]
    torch.save({"args": {**train_options.parse_settings(["--out", "x"]).saved(), "teacher_data": sources,
                         "teacher_fraction": 0.6}}, state)
    repeated = [item for source in sources for item in ("--teacher-data", source)]
    again = train_options.parse_arguments(["--out", "y", "--resume", str(state), *repeated])
    assert again.teacher_data == sources and again.teacher_fraction == 0.6
    assert train_options.parse_arguments(["--out", "y", "--resume", str(state)]).teacher_data == sources
    other = train_options.parse_arguments(["--out", "y", "--resume", str(state), "--teacher-data", sources[0]])
    assert other.teacher_data == sources[:1]  # given again, the command line's entries are the run's


def test_a_run_stopped_between_checkpoints_and_resumed_logs_each_step_once(tmp_path):
    out = tmp_path / "run"
    common = ["--synthetic-size", "32x64", "--synthetic-max-disparity", "20", "--validate-every", "1000",
              "--log-every", "1", "--checkpoint-every", "2", "--precision", "fp32", *TINY]
    assert train.main(["--out", str(out), "--steps", "2", *common]) == 0
    shutil.copy(out / "train_state.pt", tmp_path / "step2.pt")
    assert train.main(["--out", str(out), "--steps", "4", "--resume", str(out / "train_state.pt")]) == 0
    stale = [row["loss"] for row in log_rows(out)]
    # As if that second run had been killed before its checkpoint at step 4: resume from step 2.
    assert train.main(["--out", str(out), "--steps", "4", "--resume", str(tmp_path / "step2.pt")]) == 0
    rows = log_rows(out)
    assert [int(row["step"]) for row in rows] == [1, 2, 3, 4]
    assert [row["loss"] for row in rows] == stale  # the same steps again: a resume is exact


def test_moving_average_is_what_model_pt_holds(tmp_path):
    out = tmp_path / "run"
    assert train.main(["--out", str(out), "--steps", "5", "--ema-decay", "0.5", "--synthetic-size", "32x64",
                       "--synthetic-max-disparity", "20", "--validate-every", "5", "--precision", "fp32", *TINY]) == 0
    state = torch.load(out / "train_state.pt", weights_only=True)
    shipped = load_checkpoint(out / "model.pt").state_dict
    name = "features.residual.0.body.0.weight"
    assert torch.equal(shipped[name], state["average"]["module." + name])
    assert not torch.equal(shipped[name], state["model"][name])  # the average lags the raw weights
    assert int(state["average"]["n_averaged"]) == 5


def test_best_validated_weights_are_kept_beside_the_latest_and_survive_a_resume(tmp_path):
    """best.pt holds the weights of the lowest validation EPE in log.csv (its step and figures in
    the metadata), whichever half of a resumed run it came from; model.pt the latest."""
    out = tmp_path / "run"
    common = ["--out", str(out), "--data", "folder", "--data-root", str(one_pair_folder(tmp_path)),
              "--validate-every", "5", "--checkpoint-every", "10", "--log-every", "5", "--precision", "fp32",
              "--lr", "3e-3", *TINY]
    assert train.main([*common, "--steps", "20"]) == 0
    assert train.main([*common, "--steps", "40", "--resume", str(out / "train_state.pt")]) == 0
    validated = [(float(row["val_epe_px"]), int(row["step"])) for row in log_rows(out) if row["val_epe_px"]]
    assert [step for _, step in validated] == [5, 10, 15, 20, 25, 30, 35, 40]
    best_epe, best_step = min(validated)
    best = load_checkpoint(out / "best.pt", expected={"k": 3, "refinement_levels": 1})
    assert best.metadata["best_validation"]["step"] == best_step == best.metadata["iterations"]
    assert best.metadata["best_validation"]["epe_px"] == pytest.approx(best_epe, abs=1e-4)
    assert load_checkpoint(out / "model.pt").metadata["iterations"] == 40
    latest, kept = load_checkpoint(out / "model.pt").state_dict, best.state_dict
    assert (best_step == 40) == all(torch.equal(latest[key], kept[key]) for key in latest)


def _sample(seed: int, height: int, width: int, *, right: bool = True) -> dict:
    pair = generate_pair(seed, SceneConfig(height=height, width=width, max_disparity=12.0))
    sample = {"left": torch.from_numpy(pair.left.copy()).permute(2, 0, 1).float(),
              "right": torch.from_numpy(pair.right.copy()).permute(2, 0, 1).float(),
              "disparity": torch.from_numpy(pair.disparity_left.copy())[None]}
    if right:
        sample["disparity_right"] = torch.from_numpy(pair.disparity_right.copy())[None]
    return sample


def test_training_views_crop_each_sample_and_pad_pairs_of_different_sizes():
    small, large = _sample(1, 40, 72, right=False), _sample(2, 56, 100)
    left, right, target, labelled, teacher = steps.training_views([small, large], crop="", both_views=True, factor=8,
                                                          generator=torch.Generator().manual_seed(0))
    # small, large, large's swapped mirrored view; padded to 56x100 rounded up to 8: 56x104
    assert left.shape == right.shape == (3, 3, 56, 104) and target.shape == (3, 1, 56, 104)
    assert labelled.tolist() == [True, True, True] and teacher.tolist() == [False, False, False]
    torch.testing.assert_close(left[0, :, :40, :72], small["left"], rtol=0, atol=0)
    torch.testing.assert_close(left[0, :, 39, 72:], small["left"][:, 39, 71:72].expand(3, 32), rtol=0, atol=0)
    assert torch.isnan(target[0, :, 40:]).all() and torch.isnan(target[0, :, :, 72:]).all()
    assert torch.isfinite(target[0, :, :40, :72]).all()
    torch.testing.assert_close(left[2, :, :, :100], large["right"].flip(-1), rtol=0, atol=0)
    torch.testing.assert_close(target[2, :, :, :100], large["disparity_right"].flip(-1), rtol=0, atol=0)
    # Crops: each sample its own window, drawn as random_crop draws it for that sample alone.
    crops = steps.training_views([large, {**small, "labelled": torch.tensor(False)}], crop="32x64",
                                 both_views=False, factor=8, generator=torch.Generator().manual_seed(5))
    assert crops[0].shape == (2, 3, 32, 64) and crops[3].tolist() == [True, False]
    generator = torch.Generator().manual_seed(5)
    for index, sample in enumerate((large, small)):
        alone = steps.random_crop(sample, "32x64", generator)
        torch.testing.assert_close(crops[0][index], alone["left"], rtol=0, atol=0)
        torch.testing.assert_close(crops[2][index], alone["disparity"], rtol=0, atol=0, equal_nan=True)


def test_batches_of_real_pairs_of_different_sizes_train(tmp_path):
    """--batch-size 2 on real pairs of two sizes without crops: each step's batch is padded."""
    data = tmp_path / "train"
    _write_pairs_csv(data)
    big = data / "middlebury2006" / "ThirdSize" / "s1"
    for name in ("view1.png", "view5.png", "disp1.png", "disp5.png"):  # one scene at 64x120 instead of 48x96
        image = cv2.imread(str(big / name), cv2.IMREAD_UNCHANGED)
        cv2.imwrite(str(big / name), cv2.resize(image, (120, 64), interpolation=cv2.INTER_NEAREST))
    csv_path = data / "pairs.csv"
    csv_path.write_text(csv_path.read_text().replace("s1/disp1.png,96,48", "s1/disp1.png,120,64"))
    out = tmp_path / "run"
    assert train.main(["--out", str(out), "--data", "pairs_csv", "--data-root", str(data), "--batch-size", "2",
                       "--steps", "3", "--log-every", "1", "--validate-every", "1000", "--precision", "fp32",
                       *TINY]) == 0
    losses = [float(row["loss"]) for row in log_rows(out)]
    assert len(losses) == 3 and all(np.isfinite(losses) & (np.array(losses) > 0))


def test_compiled_step_has_the_eager_gradients(tmp_path, monkeypatch):
    """--compile (torch.compile, forward and backward) computes the gradients eager computes, and
    trains. Compiled with aot_eager: the graphs the trainer's compile captures (dynamo) and splits
    into forward and backward (AOT autograd) run as they are, without inductor's code generation,
    which costs two minutes on two cores and is torch's own (test_fast checks inductor's output)."""
    compile_with_inductor = torch.compile
    monkeypatch.setattr(torch, "compile", lambda model, **kwargs: compile_with_inductor(
        model, **{**kwargs, "backend": "aot_eager"}))
    samples = [_sample(3, 32, 64), _sample(4, 32, 64)]
    gradients = []
    for compiled in (False, True):
        # batch norm frozen, as every fine-tune trains
        args = train_options.parse_settings(["--out", str(tmp_path / f"run{int(compiled)}"), "--precision", "fp32",
                                      "--freeze-bn-after", "0", *TINY, *(["--compile"] if compiled else [])])
        trainer = Trainer(args, setup_runtime())
        assert isinstance(trainer.network, torch._dynamo.eval_frame.OptimizedModule) == compiled
        loss = trainer.train_step(samples)
        gradients.append((loss, torch.cat([p.grad.detach().flatten() for p in trainer.model.parameters()]).double()))
    (eager_loss, eager), (compiled_loss, compiled) = gradients
    assert compiled_loss == pytest.approx(eager_loss, rel=1e-4)
    assert float(eager.norm()) > 0 and float((compiled - eager).norm() / eager.norm()) < 1e-3


def test_channels_last_step_matches_the_contiguous_one(tmp_path):
    samples = [_sample(5, 32, 64)]
    results = []
    for layout in ("off", "on"):
        args = train_options.parse_settings(["--out", str(tmp_path / layout), "--precision", "fp32",
                                             "--channels-last", layout, "--freeze-bn-after", "-1", *TINY])
        trainer = Trainer(args, setup_runtime())
        convolutions = [m for m in trainer.model.modules() if isinstance(m, torch.nn.Conv3d)]
        assert convolutions[0].weight.is_contiguous(memory_format=torch.channels_last_3d) == (layout == "on")
        results.append((trainer.train_step(samples), [p.grad.detach().clone() for p in trainer.model.parameters()]))
    assert results[1][0] == pytest.approx(results[0][0], rel=1e-4)
    largest = max(float(g.abs().max()) for g in results[0][1])
    assert max(float((a - b).abs().max()) for a, b in zip(results[0][1], results[1][1])) < 1e-3 * largest


def test_a_hint_aware_run_from_an_unguided_file_starts_from_its_output_and_trains_the_hints(tmp_path):
    """--hints sgbm from an unguided --finetune file: the network is widened by zero input
    weights (the source's output at step 0, with or without hints), the real pairs carry the
    matcher's hints into the step, and --freeze-matching leaves the features and the cost filter
    as they were while the hint weights learn."""
    base = tmp_path / "base"
    common = ["--precision", "fp32", "--validate-every", "1000", *TINY]
    assert train.main(["--out", str(base), "--steps", "1", "--synthetic-size", "32x64",
                       "--synthetic-max-disparity", "20", *common]) == 0
    root = tmp_path / "train"
    _write_pairs_csv(root, count=2)
    argv = ["--out", str(tmp_path / "aware"), "--finetune", str(base / "model.pt"), "--data", "pairs_csv",
            "--data-root", str(root), "--hints", "sgbm", "--hint-free-fraction", "0", "--freeze-matching",
            "--teacher-cache", str(tmp_path / "cache"), "--lr", "1e-2", *common]
    args = train_options.parse_settings([*argv, "--steps", "3"])
    trainer = Trainer(args, setup_runtime())
    source = load_checkpoint(base / "model.pt").build_model().eval()
    model = trainer.model.eval()
    assert model.config.hints == 1
    sample = trainer.dataset[0]
    assert "hints" in sample and torch.isfinite(sample["hints"]).float().mean() > 0.2
    left, right = sample["left"][None], sample["right"][None]
    with torch.no_grad():
        want = source(left, right)["disparity"]
        # equal but for the summation order of a wider convolution
        torch.testing.assert_close(model(left, right, sample["hints"][None])["disparity"], want, rtol=0, atol=1e-5)
    frozen = {name: value.clone() for name, value in model.state_dict().items() if not name.startswith("refinements")}
    trainer.run()
    after = trainer.model.state_dict()
    assert all(torch.equal(after[name], value) for name, value in frozen.items())  # running statistics too
    assert after["refinements.0.hint_input.weight"].abs().sum() > 0


def test_teacher_pairs_give_half_their_labels_as_hints_and_keep_the_rest_for_the_loss(tmp_path):
    from stereonet_ros.core.matcher import MatcherSettings
    from stereonet_ros.data.datasets import MixedStereo
    from stereonet_ros.data.readers import BenchmarkDataset, read_pairs_csv
    from stereonet_ros.data.teacher import TeacherCache, with_hints
    root = tmp_path / "train"
    _write_pairs_csv(root, count=2)
    files = with_hints(list(read_pairs_csv(root)), TeacherCache(tmp_path / "cache", MatcherSettings(max_disparity=32)))
    real = BenchmarkDataset(files, cache=True)
    mixed = MixedStereo(real=real, synthetic=None, real_fraction=1.0, teacher=real, teacher_fraction=0.5,
                        hints=True, hint_free_fraction=0.25, min_size=(32, 64), crop=True)
    kinds = {"teacher": 0, "labelled": 0, "none": 0}
    for index in range(40):
        sample = mixed[index]
        hinted = torch.isfinite(sample["hints"])
        if not hinted.any():
            kinds["none"] += 1
        elif bool(sample.get("teacher", False)):
            kinds["teacher"] += 1
            assert not (hinted & torch.isfinite(sample["disparity"])).any()  # the loss never sees a hint
        else:
            kinds["labelled"] += 1
            assert torch.isfinite(sample["disparity"]).float().mean() > 0.9  # the whole ground truth kept
    assert min(kinds.values()) >= 4, kinds


def test_a_served_hints_run_trains_on_the_nodes_hints_and_selects_where_the_network_decides(tmp_path):
    """--hints served (issue 48): the step's views carry the node's hints (generated scenes too) and
    loss weights, the run trains, and its validation scores the served output (the snap
    included) on only the pixels the fusion leaves to the network (fewer than all of them: the
    figure differs from the all-pixel one, and from the network's own value there)."""
    from stereonet_ros.training.validation import validate_groups
    root = tmp_path / "train"
    _write_pairs_csv(root, count=2)
    argv = ["--out", str(tmp_path / "served"), "--data", "pairs_csv", "--data-root", str(root), "--hints", "served",
            "--synthetic-fraction", "0.5", "--crop", "48x96", "--served-weight", "4", "--precision", "fp32",
            "--validate-every", "2", "--steps", "2", "--teacher-cache", str(tmp_path / "cache"), *TINY]
    trainer = Trainer(train_options.parse_settings(argv), setup_runtime())
    assert trainer.model.config.hints == 1 and trainer.served is not None
    *_, hints, weights = trainer._network_inputs([trainer.dataset[index] for index in range(4)])
    assert torch.isfinite(hints).float().mean() > 0.2
    assert set(torch.unique(weights).tolist()) == {1.0, 4.0}
    trainer.run()
    assert (tmp_path / "served" / "best.pt").is_file()
    from stereonet_ros.core.fusion import fuse, network_decided
    from stereonet_ros.core.loss import valid_ground_truth
    from stereonet_ros.core.model import pad_to_multiple
    from stereonet_ros.training.train.hints import ServedHints
    decided = validate_groups(trainer.model, trainer.validation, served=True, device=torch.device("cpu"),
                              autocast=contextlib.nullcontext, max_disparity=31)
    label, dataset = trainer.validation[0]
    errors, own_errors, shares = [], [], []
    model = trainer.model.eval()
    for index in range(len(dataset)):  # the figure by hand: the node's hints in, fused, the network's pixels counted
        sample = dataset[index]
        hints = ServedHints(max_disparity=31).hints(sample["left"], sample["right"])
        with torch.no_grad():
            out = model(*(pad_to_multiple(sample[key][None], 8) for key in ("left", "right")),
                        pad_to_multiple(hints[None], 8, value=float("nan")))["disparity"][0, :, :48, :96]
        mask = valid_ground_truth(sample["disparity"], 31) & network_decided(hints)
        served = fuse(out, torch.zeros_like(out), hints)[0]
        errors.append((served - sample["disparity"]).abs()[mask].mean().item())
        own_errors.append((out - sample["disparity"]).abs()[mask].mean().item())
        shares.append(mask.float().mean().item() / valid_ground_truth(sample["disparity"], 31).float().mean().item())
    assert 0.0 < np.mean(shares) < 0.9  # the pixels counted are a part of the labelled ones
    assert decided[label][-1] == pytest.approx(np.mean(errors), rel=1e-4)
    assert abs(np.mean(errors) - np.mean(own_errors)) > 1e-3  # the snap changed what is scored
