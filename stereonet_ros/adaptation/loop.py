"""Adaptation to one camera from its own recording, without ground truth: `stereonet_adapt`'s loop.

The frames of the recording get the teacher's labels (data/teacher.py: SGBM's confident pixels);
the network is fine-tuned on them with the trainer's pieces (the paper's robust loss with c = 0.5
on the kept pixels, scale and photometric augmentation, random crops, frozen batch norm, AdamW),
a batch of ``batch_size`` frames a step, each cropped on its own (the trainer's training_views),
channels-last: on a CPU torch's fp32 3D convolution falls to its reference kernel at batch 1, so
two crops a step cost about what one does; on a CPU in fp32 the refinement's weight gradients are
band products (adaptation/conv_backward.py: torch's are slow there). Optional terms
where the teacher is silent (off by default unless measured to pay): a photometric term (the right
view warped into the left) and a second teacher, a moving average of the network, used where its
left and right views agree.
Some frames, spread over the recording, are held back: every evaluation measures on them the
agreement with the teacher on its confident pixels (EPE, px) and the photometric error of the
right view warped into the left (mean absolute grey-level difference, 0..255). The weights with
the best held-back agreement are kept; adaptation stops at the time limit, or when that figure has
not improved for ``patience`` evaluations, or on Ctrl-C (the best so far is kept).

A hint-aware network (core/model.py; the guide's third way) adapts with the guide's hints: a
random half of each crop's teacher pixels (in blocks) as its hints and the loss on the other half,
as in training (data/datasets.py: MixedStereo); its held-back frames are judged the same way, each
with a fixed half as hints and the other half as the figure.

Fed by a list of pairs, it knows no bags: tools/adapt.py reads the recording. No ground truth is
read here, ever.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import hashlib
import os
import pathlib
import time
from collections.abc import Callable

import numpy as np
import torch

from stereonet_ros.adaptation.conv_backward import use_band_gradients
from stereonet_ros.core.fast import to_channels_last
from stereonet_ros.core.loss import (
    hierarchical_loss,
    masked_photometric_loss,
    valid_ground_truth,
    visible_in_right_view,
    warp_right_to_left,
)
from stereonet_ros.core.matcher import MatcherSettings
from stereonet_ros.core.model import StereoNet, upsample_disparity
from stereonet_ros.core.predictor import resolve_precision
from stereonet_ros.data.datasets import HINT_FREE_FRACTION, MixedStereo, split_hints
from stereonet_ros.data.readers import BenchmarkDataset, SampleFile, StereoSample
from stereonet_ros.data.teacher import TeacherCache, with_teacher_labels
from stereonet_ros.training.train.steps import (
    AUTOCAST_DTYPES,
    autocast_context,
    moving_average,
    pad_batch,
    set_training_mode,
    training_views,
)

STATE_FORMAT = "stereonet_ros.adapt_state"
# What an adapted checkpoint's metadata says taught it (the teacher's settings, data/teacher.py).
TEACHER_DESCRIPTION = "OpenCV SGBM's confident pixels (uniqueness 15, left-right check 1 px)"
MIN_FRAMES = 4
MAX_GRADIENT_NORM = 10.0
AVERAGE_TEACHER_AGREEMENT_PX = 1.0  # the moving average labels a pixel where its two views agree this well


class AdaptationError(ValueError):
    """Inputs the adaptation cannot use (too few frames, a state file of another run)."""


@dataclasses.dataclass(frozen=True)
class AdaptationSettings:
    """minutes: wall-clock budget of this call; max_steps: 0 = no step limit; crop: (H, W) of the
    training crops, shrunk to fit small frames; batch_size: crops a step (each from its own
    frame draw); channels_last: NHWC convolutions; lr: AdamW learning rate; loss_scale: the robust
    loss's c in px; scale_range: random rescaling of a frame (disparities scale with it);
    evaluate_every: steps between held-back evaluations; patience: evaluations without a better
    held-back figure before stopping; hold_out_every: one frame in this many is held back;
    photometric_weight: weight of the photometric term on the pixels the teacher left unlabelled
    and the network shows visible in the right view (0 = off); average_teacher_decay: decay of the
    network's moving average whose left-right-consistent disparities label what SGBM left
    unlabelled (0 = off); weight_average_decay: decay a step of the weights' moving average, which
    is what is evaluated, kept and handed back (0 = the trained weights themselves); band_gradients:
    the refinement's convolutions compute their weight gradient as band products when training on
    a CPU in fp32 (adaptation/conv_backward.py; the same gradients, faster)."""

    minutes: float = 10.0
    max_steps: int = 0
    crop: tuple[int, int] = (128, 320)
    batch_size: int = 2
    channels_last: bool = True
    lr: float = 3e-4  # each default's measurement: docs/adaptation.md, "Where the defaults come from"
    loss_scale: float = 0.5
    scale_range: tuple[float, float] = (0.8, 1.25)
    evaluate_every: int = 50
    patience: int = 20  # a smaller one stopped runs that were still gaining
    hold_out_every: int = 4
    seed: int = 0
    precision: str = "auto"
    teacher: MatcherSettings = MatcherSettings()
    photometric_weight: float = 0.0
    average_teacher_decay: float = 0.0
    weight_average_decay: float = 0.95  # the average sits closer to the minimum the weights wander around
    band_gradients: bool = True  # the same gradients, faster on a CPU in fp32 (adaptation/conv_backward.py)


@dataclasses.dataclass
class AdaptationResult:
    before: dict[str, float]
    after: dict[str, float]
    best_step: int
    steps: int
    minutes: float  # wall-clock minutes of training, over every resumed call
    stopped: str  # why it ended: time limit, step limit, no improvement, interrupted
    history: list[dict]
    skipped_steps: int = 0  # steps whose loss or gradient was not finite (not applied)
    restores: int = 0  # times a non-finite evaluation sent the weights back to the best ones


def split_frames(count: int, *, every: int) -> tuple[list[int], list[int]]:
    """Indices (training, held back) of ``count`` frames: one in ``every``, from the middle of each
    block, so the held-back frames are spread over the recording and are not its last ones."""
    if count < MIN_FRAMES:
        raise AdaptationError(f"{count} usable stereo pairs found; adaptation needs at least {MIN_FRAMES}")
    held = [index for index in range(count) if index % every == every // 2] or [count // 2]
    return [index for index in range(count) if index not in held], held


def frames_fingerprint(pairs: list[tuple[str, np.ndarray, np.ndarray]]) -> str:
    digest = hashlib.sha256()
    for name, left, right in pairs:
        digest.update(name.encode())
        digest.update(np.ascontiguousarray(left[::7, ::7]).tobytes())
        digest.update(np.ascontiguousarray(right[::7, ::7]).tobytes())
    return digest.hexdigest()


class Adaptation:
    """One adaptation run of ``model`` on ``pairs`` ((name, left, right) with (H, W, 3) RGB uint8
    views), resumable from ``state_path`` (written at every evaluation, atomically).

    ``pairs`` None: no frames yet; the online worker (adaptation/worker.py) gives them, and changes
    them, with use_frames(), keeping the model and the optimiser's state."""

    def __init__(self, model: StereoNet, pairs: list[tuple[str, np.ndarray, np.ndarray]] | None,
                 settings: AdaptationSettings, *, cache: TeacherCache | None = None,
                 state_path: pathlib.Path | None = None, device: torch.device = torch.device("cpu")) -> None:
        self.model, self.settings, self.device, self.state_path = model.to(device), settings, device, state_path
        if settings.channels_last:
            to_channels_last(self.model)
        self.dtype = AUTOCAST_DTYPES[resolve_precision(settings.precision, device)]
        if settings.band_gradients and device.type == "cpu" and self.dtype is None:
            use_band_gradients(self.model)  # before the moving averages copy the model
        self.optimizer = torch.optim.AdamW(self.model.parameters(), lr=settings.lr)
        self.average = moving_average(self.model, settings.average_teacher_decay)
        self.weight_average = moving_average(self.model, settings.weight_average_decay)
        self.crop_generator = torch.Generator().manual_seed(settings.seed)
        self.step, self.elapsed_s, self.history, self.pixels = 0, 0.0, [], 0
        self.skipped_steps, self.restores = 0, 0  # non-finite steps skipped; returns to the best weights
        self.best_state, self.best_figure, self.best_step, self.before = None, float("inf"), 0, None
        self.training_indices, self.held_indices, self.names, self.fingerprint = [], [], [], ""
        self.held, self.samples, self.crop = [], None, ""
        if pairs is None:
            return
        self.training_indices, self.held_indices = split_frames(len(pairs), every=settings.hold_out_every)
        self.names = [name for name, _, _ in pairs]
        self.fingerprint = frames_fingerprint(pairs)
        self.cache = cache or TeacherCache(settings=settings.teacher)
        files = with_teacher_labels([SampleFile(name, functools.partial(StereoSample, name=name, left=left, right=right,
                                                                        disparity=np.zeros(left.shape[:2], np.float32)))
                                     for name, left, right in pairs], self.cache)
        labelled = BenchmarkDataset(files, cache=True)
        self.use_frames(BenchmarkDataset([files[index] for index in self.training_indices], cache=True),
                        [labelled[index] for index in self.held_indices], size=pairs[0][1].shape[:2])

    def use_frames(self, training: torch.utils.data.Dataset, held: list[dict], *, size: tuple[int, int]) -> None:
        """Adapt from now on with ``training`` (samples whose disparity is the teacher's labels) and
        measure on ``held`` (such samples as dicts of tensors); frames of ``size`` (H, W) px."""
        crop = self._crop(size)
        self.crop = f"{crop[0]}x{crop[1]}"
        self.held = held
        if self.hint_aware:  # the teacher's labels are the hints too: drawn as the teacher's pairs, split
            training = LabelsAsHints(training)
            self.held = [held_back_hints(sample, index) for index, sample in enumerate(held)]
        self.samples = MixedStereo(real=training, synthetic=None, real_fraction=1.0, seed=self.settings.seed,
                                   scale_range=self.settings.scale_range, min_size=crop, crop=True,
                                   teacher=training if self.hint_aware else None,
                                   teacher_fraction=1.0 if self.hint_aware else 0.0, hints=self.hint_aware,
                                   hint_free_fraction=HINT_FREE_FRACTION)

    @property
    def hint_aware(self) -> bool:
        return bool(self.model.config.hints)

    def _crop(self, size: tuple[int, int]) -> tuple[int, int]:
        factor = self.model.config.downsample_factor
        height, width = (min(want, have) // factor * factor for want, have in zip(self.settings.crop, size))
        if width <= self.model.config.max_disparity // 2 or height < 2 * factor:
            raise AdaptationError(f"frames of {size[1]}x{size[0]} are too small to adapt on")
        return height, width

    @property
    def candidate(self) -> StereoNet:
        """The network that is evaluated, kept and handed back: the weights' moving average when
        weight_average_decay is on (it follows the trained weights without their step-to-step
        noise), else the trained network itself."""
        return self.weight_average.module if self.weight_average is not None else self.model

    @torch.no_grad()
    def evaluate(self, network: StereoNet | None = None) -> dict[str, float]:
        """Held-back figures of ``network`` (the candidate by default): teacher_epe_px and
        teacher_bad2 (% of the teacher's confident pixels more than 2 px off), photometric_error
        (0..255 grey levels)."""
        network = network or self.candidate
        network.eval()
        absolute, photometric, kept = [], [], 0
        for sample in self.held:
            left, right, target = pad_batch(sample["left"][None], sample["right"][None], sample["disparity"][None],
                                            self.model.config.downsample_factor)
            left, right, target = left.to(self.device), right.to(self.device), target.to(self.device)
            hints = None
            if "hints" in sample:
                hints = pad_batch(sample["left"][None], sample["right"][None], sample["hints"][None],
                                  self.model.config.downsample_factor)[2].to(self.device)
            with autocast_context(self.device, self.dtype):
                disparity = network(left, right, hints)["disparities"][-1].float()
            disparity = upsample_disparity(disparity, tuple(target.shape[-2:]))
            mask = valid_ground_truth(target, self.model.config.max_disparity)
            absolute.append((disparity - target).abs()[mask])
            kept += int(mask.sum())
            warped, inside = warp_right_to_left((right + 1) / 2, disparity)
            difference = ((left + 1) / 2 - warped).abs().mean(1, keepdim=True) * 255
            photometric.append(difference[inside > 0.5])
        errors = torch.cat(absolute)
        return {"teacher_epe_px": float(errors.mean()), "teacher_bad2": float((errors > 2).float().mean() * 100),
                "photometric_error": float(torch.cat(photometric).mean()), "teacher_pixels": kept}

    def train_step(self) -> float:
        """One step on ``batch_size`` training frames, each cropped on its own; returns the loss
        (NaN for a skipped, non-finite step)."""
        set_training_mode(self.model, frozen_batchnorm=True)
        size = self.settings.batch_size
        samples = [self.samples[self.step * size + index] for index in range(size)]
        left, right, target, _, _, *hints = (t.to(self.device) for t in training_views(
            samples, crop=self.crop, both_views=False, factor=self.model.config.downsample_factor,
            generator=self.crop_generator, hints=self.hint_aware))
        hints = hints[0] if hints else None
        if self.settings.channels_last:
            left, right = (t.contiguous(memory_format=torch.channels_last) for t in (left, right))
        if self.average is not None:
            target = self._average_teacher_labels(left, right, target)
        with autocast_context(self.device, self.dtype):
            output = self.model(left, right, hints)
        loss = hierarchical_loss(output["disparities"], target, max_disparity=self.model.config.max_disparity,
                                 scale=self.settings.loss_scale)
        if self.settings.photometric_weight:
            finest = upsample_disparity(output["disparities"][-1].detach().float(), tuple(target.shape[-2:]))
            silent = ~valid_ground_truth(target, self.model.config.max_disparity) & visible_in_right_view(finest)
            loss = loss + self.settings.photometric_weight * masked_photometric_loss(
                output["disparities"], left.float(), right.float(), silent)
        self.optimizer.zero_grad(set_to_none=True)
        self.step += 1
        self.pixels += left.shape[0] * left.shape[-2] * left.shape[-1]
        if not torch.isfinite(loss):  # a bf16 overflow: this step must not touch the weights
            self.skipped_steps += 1
            return float("nan")
        loss.backward()
        # Measured: an unclipped run went to NaN weights near step 400 in bf16 (another with the same
        # seed did not): one outsized step is enough, so steps are clipped and non-finite ones skipped.
        gradient_norm = torch.nn.utils.clip_grad_norm_(self.model.parameters(), MAX_GRADIENT_NORM)
        if not torch.isfinite(gradient_norm):
            self.optimizer.zero_grad(set_to_none=True)
            self.skipped_steps += 1
            return float("nan")
        self.optimizer.step()
        for average in (self.average, self.weight_average):
            if average is not None:
                average.update_parameters(self.model)
        return float(loss.detach())

    @torch.no_grad()
    def _average_teacher_labels(self, left: torch.Tensor, right: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """``target`` (B, 1, H, W) with its unlabelled pixels filled where the moving average's
        left disparity and its right one (from the swapped, mirrored pair) agree within 1 px."""
        network = self.average.module
        network.eval()
        with autocast_context(self.device, self.dtype):
            left_disparity = network(left, right)["disparity"].float()
            right_disparity = torch.flip(network(torch.flip(right, dims=[-1]), torch.flip(left, dims=[-1]))
                                         ["disparity"].float(), dims=[-1])
        seen_from_right, inside = warp_right_to_left(right_disparity, left_disparity)
        agree = inside & ((left_disparity - seen_from_right).abs() < AVERAGE_TEACHER_AGREEMENT_PX)
        silent = ~valid_ground_truth(target, self.model.config.max_disparity)
        return torch.where(silent & agree, left_disparity, target)

    def run(self, *, on_progress: Callable[[int, dict | None], None] = lambda step, figures: None,
            resume: bool = True) -> AdaptationResult:
        """Adapt until the time or step limit, no improvement, or Ctrl-C; the model ends holding the
        best held-back weights. ``on_progress(step, figures)`` is called after every step (figures:
        the evaluation's, on evaluation steps, else None)."""
        if resume and self.state_path is not None and self.state_path.is_file():
            self._load_state()
        if self.before is None:
            self.before = self.evaluate()
            self._keep_if_best(self.before)
        settings, started, stopped = self.settings, time.monotonic(), ""
        since_best = sum(1 for entry in self.history if entry["step"] > self.best_step)
        try:
            while not stopped:
                self.train_step()
                figures = None
                if self.step % settings.evaluate_every == 0:
                    figures = self.evaluate()
                    self.history.append({"step": self.step, **figures})
                    since_best = 0 if self._keep_if_best(figures) else since_best + 1
                    if not np.isfinite(figures["teacher_epe_px"]) or not self.trained_weights_finite():
                        self.restore(self.best_state)  # diverged anyway: back to the best weights
                    self._save_state(self.elapsed_s + time.monotonic() - started)
                on_progress(self.step, figures)
                if since_best >= settings.patience:
                    stopped = f"no improvement on the held-back frames for {settings.patience} evaluations"
                elif settings.max_steps and self.step >= settings.max_steps:
                    stopped = f"step limit {settings.max_steps}"
                elif time.monotonic() - started > settings.minutes * 60:
                    stopped = f"time limit {settings.minutes:g} min"
        except KeyboardInterrupt:
            stopped = "interrupted"
        self.elapsed_s += time.monotonic() - started
        self.model.load_state_dict(self.best_state)
        after = self.before if self.best_step == 0 else next(e for e in self.history if e["step"] == self.best_step)
        self._save_state(self.elapsed_s)
        return AdaptationResult(before=self.before, after={k: v for k, v in after.items() if k != "step"},
                                best_step=self.best_step, steps=self.step, minutes=self.elapsed_s / 60,
                                stopped=stopped, history=list(self.history), skipped_steps=self.skipped_steps,
                                restores=self.restores)

    def _keep_if_best(self, figures: dict[str, float]) -> bool:
        if not np.isfinite(figures["teacher_epe_px"]) or figures["teacher_epe_px"] >= self.best_figure:
            return False
        self.best_figure, self.best_step = figures["teacher_epe_px"], self.step
        self.best_state = copy.deepcopy(self.candidate.state_dict())
        return True

    @torch.no_grad()
    def trained_weights_finite(self) -> bool:
        """False once a step has left non-finite trained weights: every later step would be skipped,
        while the moving average (the candidate) keeps evaluating finite."""
        return all(bool(torch.isfinite(value).all()) for value in self.model.parameters())

    def restore(self, state: dict[str, torch.Tensor]) -> None:
        """Back to ``state`` (weights that evaluated finite) with a fresh optimiser: after a
        non-finite evaluation the moments are as suspect as the weights."""
        self.model.load_state_dict(state)
        self.optimizer = torch.optim.AdamW(self.model.parameters(), lr=self.settings.lr)
        self.average = moving_average(self.model, self.settings.average_teacher_decay)
        self.weight_average = moving_average(self.model, self.settings.weight_average_decay)
        self.restores += 1

    def _save_state(self, elapsed_s: float) -> None:
        if self.state_path is None:
            return
        state = {"format": STATE_FORMAT, "fingerprint": self.fingerprint, "config": self.model.config.to_dict(),
                 "model": self.model.state_dict(), "optimizer": self.optimizer.state_dict(), "step": self.step,
                 "best_state": self.best_state, "best_figure": self.best_figure, "best_step": self.best_step,
                 "before": self.before, "history": self.history, "elapsed_s": elapsed_s,
                 "crop_rng": self.crop_generator.get_state(), "skipped_steps": self.skipped_steps,
                 "restores": self.restores,
                 "weight_average": self.weight_average.state_dict() if self.weight_average is not None else None}
        temporary = self.state_path.with_name(self.state_path.name + ".tmp")
        torch.save(state, temporary)
        os.replace(temporary, self.state_path)

    def _load_state(self) -> None:
        state = torch.load(self.state_path, map_location="cpu", weights_only=True)
        if state.get("format") != STATE_FORMAT:
            raise AdaptationError(f"{self.state_path} is not a stereonet_adapt state file")
        if state["fingerprint"] != self.fingerprint or state["config"] != self.model.config.to_dict():
            raise AdaptationError(f"{self.state_path} belongs to another recording or variant; pass --restart to "
                                  "start afresh")
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.step, self.best_state, self.best_figure = int(state["step"]), state["best_state"], state["best_figure"]
        self.best_step, self.before, self.history = int(state["best_step"]), state["before"], state["history"]
        self.elapsed_s = float(state["elapsed_s"])
        self.crop_generator.set_state(state["crop_rng"])
        self.skipped_steps, self.restores = int(state.get("skipped_steps", 0)), int(state.get("restores", 0))
        if self.weight_average is not None and state.get("weight_average") is not None:
            self.weight_average.load_state_dict(state["weight_average"])


class LabelsAsHints(torch.utils.data.Dataset):
    """The teacher's pairs with their labels as their hints too (MixedStereo splits them)."""

    def __init__(self, samples: torch.utils.data.Dataset) -> None:
        self.samples = samples

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, index: int) -> dict:
        sample = self.samples[index]
        return {**sample, "hints": sample["disparity"]}


def held_back_hints(sample: dict, index: int) -> dict:
    """A held-back frame for judging a hint-aware network: a fixed half of its teacher pixels (in
    blocks, drawn from the frame's index: data/datasets.py split_hints) as its hints, the other
    half as its labels."""
    return split_hints({**sample, "hints": sample["disparity"]}, np.random.default_rng([index, 43]))


def rgb_view(image: np.ndarray, color_order: str = "rgb") -> np.ndarray:
    """A decoded view as the adaptation takes it: (H, W, 3) RGB (grey repeated, BGR reordered)."""
    if image.ndim == 2:
        return np.repeat(image[..., None], 3, axis=2)
    return np.ascontiguousarray(image[..., ::-1]) if color_order == "bgr" else image


def image_pairs_from_samples(samples: list[StereoSample]) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """(name, left, right) of samples, views as (H, W, 3) RGB uint8 (grey is repeated)."""
    return [(sample.name, rgb_view(sample.left), rgb_view(sample.right)) for sample in samples]
