"""The steps the trainer, the adaptation and the benchmarks share: one step's views from a list of
samples (crops, the swapped and mirrored view, padding), batch norm's training mode, autocast,
and the moving average of the weights. Written once here, so `stereonet_train`, `stereonet_adapt`,
the node's online worker and `stereonet_bench train` train alike; nothing here parses a command
line or starts a process group.
"""

from __future__ import annotations

import contextlib
from typing import TYPE_CHECKING

import torch

from stereonet_ros.core.model import pad_to_multiple, pad_to_size
from stereonet_ros.core.predictor import resolve_precision
from stereonet_ros.data.datasets import crop_sample, swap_and_flip

if TYPE_CHECKING:
    from stereonet_ros.training.train.hints import ServedHints

AUTOCAST_DTYPES = {"fp32": None, "bf16": torch.bfloat16, "fp16": torch.float16}


class TrainingError(ValueError):
    """Arguments, data or checkpoints the trainer cannot use; its main() turns it into exit status 2."""


def random_crop(batch: dict, crop: str, generator: torch.Generator) -> dict:
    """A window of ``crop`` ("HxW", px) of a sample's views and disparities, its corner drawn from
    ``generator`` (y first, then x)."""
    height, width = (int(v) for v in crop.split("x"))
    full_h, full_w = batch["left"].shape[-2:]
    if height > full_h or width > full_w:
        raise TrainingError(f"--crop {crop} is larger than the images ({full_w}x{full_h})")
    y = int(torch.randint(0, full_h - height + 1, (1,), generator=generator))
    x = int(torch.randint(0, full_w - width + 1, (1,), generator=generator))
    return crop_sample(batch, y, x, height, width)


def training_views(samples: list[dict], *, crop: str, both_views: bool, factor: int,
                   generator: torch.Generator, hints: bool = False,
                   served: ServedHints | None = None) -> tuple[torch.Tensor, ...]:
    """One step's network inputs from a loader's list of samples (each left, right (3, H, W),
    disparity (1, H, W) px, optional disparity_right and labelled).

    Each sample is cropped on its own (``crop`` "HxW" or "" for none; the same draws as one
    sample alone), then followed by its swapped, mirrored view when ``both_views`` and it has a
    right disparity; the views are padded to the largest among them, rounded up to ``factor``
    (images by edge replication, ground truth with NaN, which the loss ignores). Returns left,
    right (B', 3, H', W'), target (B', 1, H', W'), labelled (B',) bool and teacher (B',) bool
    (the view's labels are the teacher's); with ``hints``, also hints (B', 1, H', W') px, NaN
    where none (a swapped view and a sample without ``hints`` have none). With ``served``
    (--hints served, training/train/hints.py), each view's hints are made from the view itself as
    the node makes them, and loss weights (B', 1, H', W') follow the hints.
    """
    views = []
    for sample in samples:
        if crop:
            sample = random_crop(sample, crop, generator)
        sample = {"labelled": torch.tensor(True), "teacher": torch.tensor(False), **sample}
        views.append(sample)
        if both_views and "disparity_right" in sample:
            views.append(swap_and_flip(sample))
    size = (max(view["left"].shape[-2] for view in views), max(view["left"].shape[-1] for view in views))
    left, right, target = (torch.stack([pad_to_size(view[key], size, value=fill) for view in views])
                           for key, fill in (("left", None), ("right", None), ("disparity", float("nan"))))
    labelled, teacher = (torch.tensor([bool(view[key]) for view in views]) for key in ("labelled", "teacher"))
    padded = (*pad_batch(left, right, target, factor), labelled, teacher)
    if served is not None:
        made = [served.for_view(view, generator) for view in views]
        hint_maps, weights = (torch.stack([pad_to_size(pair[index], size, value=fill) for pair in made])
                              for index, fill in ((0, float("nan")), (1, 1.0)))
        return (*padded, pad_to_multiple(hint_maps, factor, value=float("nan")),
                pad_to_multiple(weights, factor, value=1.0))
    if not hints:
        return padded
    hint_maps = torch.stack([pad_to_size(view["hints"] if "hints" in view else torch.full_like(view["disparity"],
                                                                                              float("nan")),
                                         size, value=float("nan")) for view in views])
    return (*padded, pad_to_multiple(hint_maps, factor, value=float("nan")))


def pad_batch(left: torch.Tensor, right: torch.Tensor, target: torch.Tensor, factor: int):
    """Images (B, 3, H, W) padded by edge replication, ground truth (B, 1, H, W) with NaN (unknown:
    the loss ignores it), to multiples of ``factor``."""
    return (pad_to_multiple(left, factor), pad_to_multiple(right, factor),
            pad_to_multiple(target, factor, value=float("nan")))


def set_training_mode(model: torch.nn.Module, *, frozen_batchnorm: bool) -> None:
    """Training mode, with every batch norm in inference mode when ``frozen_batchnorm``: it then
    normalises with its running statistics and stops updating them, while its scale and shift still
    learn. A network trained on batch statistics of one scene learns to rely on them (in the
    refinement, they remove the scene's mean disparity); at inference they are replaced by running
    averages, and the refined disparity drifts by several pixels. Training the last steps under the
    inference normalisation removes that mismatch."""
    model.train()
    if frozen_batchnorm:
        for module in model.modules():
            if isinstance(module, torch.nn.modules.batchnorm._BatchNorm):
                module.eval()


def autocast_dtype(precision: str, device: torch.device):
    """The autocast dtype of ``precision`` (auto, fp32, bf16, fp16) on ``device``; None: fp32.

    auto follows the inference rule (bf16 only where the CPU has it natively: emulated bf16 is many
    times slower than fp32, measured on an AVX2-only EPYC)."""
    resolved = resolve_precision(precision, device)
    if resolved == "fp16" and device.type != "cuda":
        raise TrainingError("--precision fp16 needs CUDA; use bf16 on the CPU")
    return AUTOCAST_DTYPES[resolved]


def autocast_context(device: torch.device, dtype):
    """torch.autocast to ``dtype`` on the device's type, or no-op for fp32 (dtype None)."""
    return torch.autocast(device_type=device.type, dtype=dtype) if dtype is not None else contextlib.nullcontext()


def moving_average(model: torch.nn.Module, decay: float) -> torch.optim.swa_utils.AveragedModel | None:
    """Torch's exponential moving average of ``model``'s parameters and buffers (batch norm's
    running statistics follow the model's), ``decay`` a step; None when decay is 0 (off)."""
    if not decay:
        return None
    return torch.optim.swa_utils.AveragedModel(model, multi_avg_fn=torch.optim.swa_utils.get_ema_multi_avg_fn(decay),
                                               use_buffers=True)
