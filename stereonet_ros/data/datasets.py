"""torch Datasets for training and evaluation: the synthetic generator and real benchmark folders.

Every sample is a dict of tensors:
  left, right: (3, H, W) float32 in [-1, 1] (the paper's normalisation), RGB;
  disparity: (1, H, W) float32 pixels of the left view, NaN where there is no ground truth;
  disparity_right: (1, H, W) the right view's, when the source has it (else absent);
  valid_noc: (1, H, W) bool, non-occluded pixels with ground truth, when known;
  labelled: () bool, from MixedStereo only: False for an unlabelled pair (self-supervised term);
  teacher: () bool, from MixedStereo only: True for a pair labelled by the teacher;
  hints: (1, H, W) float32 px, the guide's matcher's confident pixels, NaN elsewhere (when asked for);
  name: str.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch.utils.data import Dataset

from stereonet_ros.core.predictor import image_to_tensor
from stereonet_ros.data.synthetic import SceneConfig, generate_pair, photometric_augment


def disparity_tensor(disparity: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(disparity, dtype=np.float32))[None]


class SyntheticStereo(Dataset):
    """Pairs from the procedural generator. Sample i is scene seed ``seed + i``: deterministic,
    so a resumed run and every DDP rank see exactly the data they would have seen.

    length: samples per "epoch" (the generator is endless; this sizes a sampler).
    augment: independent photometric changes per view (gain, gamma, noise, blur).
    """

    def __init__(self, *, length: int, seed: int = 0, config: SceneConfig = SceneConfig(),
                 augment: bool = True) -> None:
        self.length, self.seed, self.config, self.augment = length, seed, config, augment

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, index: int) -> dict:
        pair = generate_pair(self.seed + int(index), self.config)
        left, right = pair.left, pair.right
        if self.augment:
            rng = np.random.default_rng((self.seed + int(index)) * 2 + 1)
            left, right = photometric_augment(left, rng), photometric_augment(right, rng)
        valid = ~pair.occlusion_left
        return {"left": image_to_tensor(left), "right": image_to_tensor(right),
                "disparity": disparity_tensor(pair.disparity_left),
                "disparity_right": disparity_tensor(pair.disparity_right),
                "valid_noc": torch.from_numpy(valid)[None], "name": f"synthetic_{self.seed + int(index)}"}


def swap_and_flip(batch: dict) -> dict:
    """The same scene seen from the right camera, mirrored: left' = flip(right), right' = flip(left),
    disparity' = flip(right disparity). Lets one pair train with both disparity maps (paper 3.4)."""
    flip = lambda t: torch.flip(t, dims=[-1])  # noqa: E731
    swapped = {"left": flip(batch["right"]), "right": flip(batch["left"]), "disparity": flip(batch["disparity_right"])}
    for key in ("labelled", "teacher"):
        if key in batch:
            swapped[key] = batch[key]
    return swapped


def rescale_sample(sample: dict, factor: float) -> dict:
    """Resize a sample's images (area/linear) and disparity maps (nearest, values x factor), so a
    real scene teaches other disparity ranges and object sizes. NaN ground truth stays NaN."""
    import cv2
    height, width = sample["left"].shape[-2:]
    size = (max(1, round(width * factor)), max(1, round(height * factor)))
    interpolation = cv2.INTER_AREA if factor < 1 else cv2.INTER_LINEAR
    out = dict(sample)
    for key in ("left", "right"):
        image = sample[key].permute(1, 2, 0).contiguous().numpy()
        out[key] = torch.from_numpy(cv2.resize(image, size, interpolation=interpolation)).permute(2, 0, 1).contiguous()
    for key in ("disparity", "disparity_right", "hints"):
        if key in sample:
            resized = cv2.resize(sample[key][0].numpy(), size, interpolation=cv2.INTER_NEAREST) * factor
            out[key] = torch.from_numpy(resized)[None]
    out.pop("valid_noc", None)
    return out


def crop_sample(sample: dict, y: int, x: int, height: int, width: int) -> dict:
    """The sample's window of (height, width) px from row y, column x: every tensor of 3 or more
    dimensions (images, disparities, masks) is cut; the rest is kept."""
    return {key: value[..., y:y + height, x:x + width] if torch.is_tensor(value) and value.dim() >= 3 else value
            for key, value in sample.items()}


HINT_BLOCK = 32  # px: a teacher pair's hints are kept or hidden in blocks this size (of the sample as cropped)
HINT_FREE_FRACTION = 0.2  # share of a hint-aware network's samples without hints (it must stand alone too)


def split_hints(sample: dict, rng: np.random.Generator) -> dict:
    """A teacher pair's hints split from its labels: a random half of HINT_BLOCK px blocks keeps
    the hints, the other half the labels (the loss), so no pixel is both."""
    hints, labels = sample["hints"], sample["disparity"]
    height, width = hints.shape[-2:]
    blocks = rng.random((-(-height // HINT_BLOCK), -(-width // HINT_BLOCK))) < 0.5
    keep = torch.from_numpy(np.kron(blocks, np.ones((HINT_BLOCK, HINT_BLOCK), dtype=bool))[:height, :width])
    nothing = torch.full_like(labels, float("nan"))
    return {**sample, "hints": torch.where(keep, hints, nothing), "disparity": torch.where(keep, nothing, labels)}


class MixedStereo(Dataset):
    """Real labelled pairs mixed with generated ones, endless and deterministic by index.

    Sample i draws, from a generator seeded by (seed, i): real with probability ``real_fraction``
    (then a uniformly chosen real pair, scaled by a factor from ``scale_range`` and with
    independent photometric changes per view), else generated scene ``seed + i``. Indices are
    virtual (0 .. length-1), so a resumed run sees exactly what it would have seen. Every sample
    is at least ``min_size`` (H, W): a real pair scaled below it is scaled up to it.
    With ``unlabelled`` pairs, a share ``unlabelled_fraction`` of all samples is drawn from them
    first (scaled and changed like the real ones, ``labelled`` False, disparity all NaN); the
    rest is mixed as above, exactly as without them. With ``teacher`` pairs (real pairs whose
    disparity is the teacher's labels, NaN where it kept none), a share ``teacher_fraction`` of
    what remains is drawn from them next, scaled, changed and later cropped exactly like a labelled
    real pair (``labelled`` True: the same robust loss on the kept pixels; ``teacher`` True), with
    one photometric change for both views when ``teacher_same_change`` (for a photometric term);
    ``teacher_weights`` (one non-negative number per teacher pair) draws pair j with probability
    weight j / sum of weights instead of uniformly (to weight a kind of scene up).
    With ``crop``, every real, teacher and unlabelled pair is cut to ``min_size`` at a place drawn
    from the same generator, after its scaling and before its photometric change: the change is per
    pixel, so changing the crop alone gives what changing the frame and then cropping gives, at a
    fraction of the cost (measured: the change was 60 % of the trainer's loading time on whole frames).
    With ``hints`` (a hint-aware network's training; the sources' samples carry ``hints``), a share
    ``hint_free_fraction`` of the samples gets none (all NaN: the network must stand alone where
    the matcher is silent); a teacher pair's hints are a random half of its labels, in blocks of
    HINT_BLOCK px, and its loss falls on the other half (else it would learn to copy its input). A
    labelled pair keeps all its hints and its whole ground truth; a generated scene has none.
    """

    def __init__(self, *, real: Dataset, synthetic: Dataset | None, real_fraction: float, seed: int = 0,
                 length: int = 10_000_000, scale_range: tuple[float, float] = (1.0, 1.0),
                 min_size: tuple[int, int] = (0, 0), unlabelled: Dataset | None = None,
                 unlabelled_fraction: float = 0.0, teacher: Dataset | None = None,
                 teacher_fraction: float = 0.0, teacher_same_change: bool = False,
                 teacher_weights: Sequence[float] | None = None, crop: bool = False, hints: bool = False,
                 hint_free_fraction: float = HINT_FREE_FRACTION) -> None:
        if not 0.0 < real_fraction <= 1.0 or (synthetic is None and real_fraction < 1.0):
            raise ValueError(f"real_fraction {real_fraction} must be in (0, 1], and 1 without synthetic data")
        if not 0.0 <= unlabelled_fraction < 1.0 or (unlabelled is None and unlabelled_fraction > 0.0):
            raise ValueError(f"unlabelled_fraction {unlabelled_fraction} must be in [0, 1), and 0 without "
                             "unlabelled pairs")
        self.real, self.synthetic, self.real_fraction = real, synthetic, real_fraction
        if not 0.0 <= teacher_fraction <= 1.0 or (teacher is None and teacher_fraction > 0.0):
            raise ValueError(f"teacher_fraction {teacher_fraction} must be in [0, 1], and 0 without teacher pairs")
        self.unlabelled, self.unlabelled_fraction = unlabelled, unlabelled_fraction
        self.teacher, self.teacher_fraction, self.teacher_same_change = teacher, teacher_fraction, teacher_same_change
        self.teacher_p = None
        if teacher_weights is not None:
            weights = np.asarray(teacher_weights, dtype=np.float64)
            if teacher is None or weights.shape != (len(teacher),) or (weights < 0).any() or not weights.sum() > 0:
                raise ValueError(f"teacher_weights: one non-negative weight per teacher pair, not all 0 (got "
                                 f"{weights.shape[0] if weights.ndim else 0} for {len(teacher) if teacher else 0})")
            self.teacher_p = weights / weights.sum()
        self.seed, self.length, self.scale_range, self.min_size = seed, length, scale_range, min_size
        self.crop = crop and min(min_size) > 0
        if not 0.0 <= hint_free_fraction <= 1.0:
            raise ValueError(f"hint_free_fraction {hint_free_fraction} must be in [0, 1]")
        self.hints, self.hint_free_fraction = hints, hint_free_fraction
        self.config = getattr(synthetic, "config", None)

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, index: int) -> dict:
        rng = np.random.default_rng([self.seed, int(index), 77])
        sample = self._draw(index, rng)
        return self._with_hint_care(sample, rng) if self.hints else sample

    def _with_hint_care(self, sample: dict, rng: np.random.Generator) -> dict:
        """The sample's hints as the class docstring says (after its scaling and crop)."""
        nothing = torch.full_like(sample["disparity"], float("nan"))
        hints = sample.get("hints")
        if hints is None or rng.random() < self.hint_free_fraction:
            return {**sample, "hints": nothing}
        if not bool(sample.get("teacher", False)):
            return sample
        return split_hints(sample, rng)

    def _draw(self, index: int, rng: np.random.Generator) -> dict:
        if self.unlabelled_fraction and rng.random() < self.unlabelled_fraction:
            sample = self.unlabelled[int(rng.integers(len(self.unlabelled)))]
            # The same photometric change in both views: the self-supervised loss compares them.
            return {**self._rescaled_and_changed(sample, rng, same_change=True), "labelled": torch.tensor(False)}
        if self.teacher_fraction and rng.random() < self.teacher_fraction:
            choice = rng.integers(len(self.teacher)) if self.teacher_p is None else rng.choice(len(self.teacher),
                                                                                                p=self.teacher_p)
            sample = self.teacher[int(choice)]
            return {**self._rescaled_and_changed(sample, rng, same_change=self.teacher_same_change),
                    "labelled": torch.tensor(True), "teacher": torch.tensor(True)}
        if rng.random() >= self.real_fraction:
            return {**self.synthetic[int(index)], "labelled": torch.tensor(True)}
        sample = self.real[int(rng.integers(len(self.real)))]
        return {**self._rescaled_and_changed(sample, rng), "labelled": torch.tensor(True)}

    def _rescaled_and_changed(self, sample: dict, rng: np.random.Generator, *, same_change: bool = False) -> dict:
        """The pair scaled by a factor from ``scale_range`` (at least ``min_size``) with photometric
        changes, independent per view or (``same_change``) one change for both."""
        height, width = sample["left"].shape[-2:]
        factor = float(np.exp(rng.uniform(*np.log(self.scale_range))))
        factor = max(factor, self.min_size[0] / height, self.min_size[1] / width)
        if abs(factor - 1.0) > 1e-3:
            sample = rescale_sample(sample, factor)
        height, width = sample["left"].shape[-2:]
        if self.crop and height >= self.min_size[0] and width >= self.min_size[1]:
            y, x = (int(rng.integers(have - want + 1)) for have, want in zip((height, width), self.min_size))
            sample = crop_sample(sample, y, x, *self.min_size)
        shared_seed = int(rng.integers(2 ** 32)) if same_change else None
        for key in ("left", "right"):
            as_uint8 = ((sample[key].permute(1, 2, 0).contiguous().numpy() + 1.0) * 127.5).clip(0, 255).astype(np.uint8)
            view_rng = rng if shared_seed is None else np.random.default_rng(shared_seed)
            sample[key] = image_to_tensor(photometric_augment(as_uint8, view_rng))
        return sample
