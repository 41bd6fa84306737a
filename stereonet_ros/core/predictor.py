"""The ROS-free inference core: numpy images in, disparity and confidence out.

Shared by the node, the replay, the demo and the evaluator, so device choice, precision,
normalisation and padding live in one place.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import os
from collections.abc import Sequence

import cv2
import numpy as np
import torch

from stereonet_ros.core.checkpoint import Checkpoint, load_checkpoint, resolve_weights
from stereonet_ros.core.confidence import DECIDED_METADATA_KEY, ConfidenceCalibration
from stereonet_ros.core.fast import input_transform, prepare_for_inference
from stereonet_ros.core.model import StereoNet, pad_to_multiple

LOGGER = logging.getLogger("stereonet_ros.core.predictor")
PRECISIONS = ("auto", "fp32", "fp16", "bf16")
COLOR_ORDERS = ("rgb", "bgr")


@dataclasses.dataclass
class Prediction:
    """disparity: (H, W) float32, pixels, left-image convention x_right = x_left - d.
    confidence: (H, W) float32 in 0..1: the probability that the disparity is within 2 px where the
    checkpoint carries a calibration (core/confidence.py; the shipped files do), else the softmax
    mass within one candidate of the chosen disparity."""

    disparity: np.ndarray
    confidence: np.ndarray


def resolve_device(device: str) -> torch.device:
    """``auto`` = CUDA if available else CPU; ``cpu``, ``cuda``, ``cuda:N`` as given (checked)."""
    if device == "auto":
        chosen = torch.device("cuda" if torch.cuda.is_available() else "cpu")
        LOGGER.info("device 'auto' chose %s%s", chosen,
                    f" ({torch.cuda.get_device_name(chosen)})" if chosen.type == "cuda" else " (no CUDA device found)")
        return chosen
    try:
        chosen = torch.device(device)
    except RuntimeError as error:
        raise ValueError(f"invalid device {device!r}: expected auto, cpu, cuda or cuda:N") from error
    if chosen.type not in ("cpu", "cuda"):
        raise ValueError(f"unsupported device {device!r}: expected auto, cpu, cuda or cuda:N")
    if chosen.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"device {device!r} requested but CUDA is not available (use 'auto' or 'cpu')")
        if chosen.index is not None and chosen.index >= torch.cuda.device_count():
            raise ValueError(f"device {device!r} requested but only {torch.cuda.device_count()} CUDA device(s) exist")
    return chosen


def compile_network(network: torch.nn.Module, device: torch.device):
    """torch.compile for a fixed input size. On the CPU, inductor's freezing lets it prepack the
    (constant) weights for oneDNN and fuse convolution + bias + leaky ReLU / residual add, which
    is where most of the gain over eager comes from (docs/speed.md)."""
    if device.type == "cpu":
        import torch._inductor.config as inductor_config
        inductor_config.freezing = True
        # Kernels read the thread count when they run, not when compiled: the node gives a core to
        # online adaptation and takes it back between frames (torch.set_num_threads).
        inductor_config.cpp.dynamic_threads = True
        return torch.compile(network, dynamic=False)
    # CUDA: "reduce-overhead" captures CUDA graphs, so a frame is one graph launch, no host syncs.
    return torch.compile(network, dynamic=False, mode="reduce-overhead")


def native_bf16_cpu() -> bool:
    """Whether this CPU computes bf16 natively (AVX512-BF16 or AMX); elsewhere bf16 is emulated
    and slower than fp32."""
    checks = [getattr(torch.cpu, name, None) for name in ("_is_avx512_bf16_supported", "_is_amx_tile_supported")]
    return any(check() for check in checks if check is not None)


def resolve_precision(precision: str, device: torch.device) -> str:
    """``auto`` -> fp16 on CUDA, bf16 on CPUs with native bf16, else fp32 (the fastest accurate
    choice measured by stereonet_bench model; docs/speed.md)."""
    if precision != "auto":
        return precision
    if device.type == "cuda":
        return "fp16"
    return "bf16" if native_bf16_cpu() else "fp32"


def precision_reason(requested: str, chosen: str, device: torch.device) -> str:
    """Why the predictor runs in ``chosen``, in words for a log line or a status field."""
    if requested != "auto":
        return f"{chosen}, as set"
    if device.type == "cuda":
        return "fp16: auto on CUDA"
    if chosen == "bf16":
        return "bf16: auto, this CPU computes bf16 natively (AVX512-BF16 or AMX)"
    return ("fp32: auto, this CPU has no native bf16 (no AVX512-BF16 or AMX), where bf16 would be emulated and "
            "slower than fp32")


def image_to_tensor(image: np.ndarray, *, color_order: str = "rgb") -> torch.Tensor:
    """One image as a (3, H, W) float32 tensor normalised to [-1, 1] (section 3.4 of the paper).

    image: (H, W) grey or (H, W, 3) colour; uint8 (0..255), uint16 (0..65535) or float in 0..1.
    Grey is replicated to three channels (as a view: ``.contiguous()`` before writing into it);
    BGR is reordered to RGB so the network sees one order.
    """
    if not isinstance(image, np.ndarray):
        raise ValueError(f"expected a numpy array, got {type(image).__name__}")
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[..., 0]
    if image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] != 3):
        raise ValueError(f"expected an HxW or HxWx3 image, got shape {image.shape}")
    if image.size == 0:
        raise ValueError(f"image is empty (shape {image.shape})")
    # One pass per channel on the input's own channels (a grey image is replicated only at the
    # end), in torch: this runs for every frame and was the largest cost outside the network.
    if image.dtype == np.uint8 or image.dtype == np.uint16:
        full_scale = 255.0 if image.dtype == np.uint8 else 65535.0
        source = np.ascontiguousarray(image if image.dtype == np.uint8 else image.astype(np.int32))
        if not source.flags.writeable:  # a message's buffer: torch wants memory it may own
            source = source.copy()
        tensor = torch.from_numpy(source).to(torch.float32)
        tensor.mul_(2.0 / full_scale).sub_(1.0)
    elif np.issubdtype(image.dtype, np.floating):
        scaled = image.astype(np.float32, copy=False)
        if not np.isfinite(scaled).all():
            raise ValueError("image contains non-finite values (NaN or inf)")
        tensor = torch.from_numpy(np.ascontiguousarray(scaled)) * 2.0 - 1.0
    else:
        raise ValueError(f"unsupported image dtype {image.dtype}: expected uint8, uint16 or float")
    if tensor.dim() == 2:
        return tensor.unsqueeze(0).expand(3, -1, -1)  # a view: stacking into a batch copies it once
    if color_order == "bgr":
        tensor = tensor.flip(-1)
    return tensor.permute(2, 0, 1)


def scaled_views(images: Sequence[np.ndarray], input_scale: float) -> list[np.ndarray]:
    """Images as the network sees them at ``input_scale`` (area averaging to round(W x scale) x
    round(H x scale) px); unchanged at 1."""
    if input_scale >= 1.0:
        return list(images)
    height, width = images[0].shape[:2]
    size = (max(1, round(width * input_scale)), max(1, round(height * input_scale)))
    return [cv2.resize(image, size, interpolation=cv2.INTER_AREA) for image in images]


def scaled_hints(hints: np.ndarray, size: tuple[int, int], factor: float) -> np.ndarray:
    """Hints (H, W) px, NaN where none, as the network sees them at ``size`` (W', H') = the input
    scaled by ``factor``: the mean of the hinted pixels under each pixel (area averaging), times
    ``factor``, where at least half of them are hinted; NaN elsewhere."""
    known = np.isfinite(hints)
    total = cv2.resize(np.where(known, hints, 0).astype(np.float32), size, interpolation=cv2.INTER_AREA)
    share = cv2.resize(known.astype(np.float32), size, interpolation=cv2.INTER_AREA)
    return np.where(share >= 0.5, total / np.maximum(share, 1e-6) * factor, np.nan).astype(np.float32)


class StereoPredictor:
    """Runs a StereoNet on rectified image pairs.

    Built from a model or a checkpoint file, for a device (``auto``, ``cpu``, ``cuda``, ``cuda:N``)
    and a precision (``fp32``; ``fp16`` on CUDA only; ``bf16``).
    Inputs of any size at least 2^K in each dimension are padded (edge-replicated, at the right and
    bottom, so no pixel moves and disparities are unchanged) to a multiple of 2^K and cropped back.

    optimize (default): the fast path of core/fast.py (batch norm folded, weights in the inference
    dtype, channels-last; disparity kept fp32). optimize=False is the reference implementation:
    the network as trained, with autocast for bf16/fp16. compile: torch.compile on top.
    """

    def __init__(self, model: StereoNet, *, device: str = "auto", precision: str = "fp32",
                 metadata: dict | None = None, optimize: bool = True, compile_model: bool = False) -> None:
        if precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
        self.device = resolve_device(device)
        requested, precision = precision, resolve_precision(precision, self.device)
        self.precision_reason = precision_reason(requested, precision, self.device)
        if precision == "fp16" and self.device.type != "cuda":
            raise ValueError("precision 'fp16' needs a CUDA device; on the CPU use 'bf16' or 'fp32'")
        self.precision = precision
        self.optimize = optimize
        self.model = model.eval().to(self.device)
        self.config = model.config
        self.metadata = dict(metadata or {})
        # None: the raw softmax mass (a checkpoint without a fitted calibration, or while fitting one)
        self.calibration = ConfidenceCalibration.from_metadata(self.metadata)
        # None: where the network decides under the guide its confidence is served as it is
        self.decided_calibration = ConfidenceCalibration.from_metadata(self.metadata, key=DECIDED_METADATA_KEY)
        self._dtype = {"fp32": None, "bf16": torch.bfloat16, "fp16": torch.float16}[precision]
        self._channels_last = optimize
        self.network = (prepare_for_inference(self.model, device=self.device, dtype=self._dtype)
                        if optimize else self.model)
        # torch.compile is lazy: it compiles on the first call of each input size. If that fails
        # (no C++ compiler, an unsupported backend), predict() falls back to the eager network.
        self._compiled = compile_network(self.network, self.device) if compile_model else None
        self.compile_requested = compile_model

    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike, *, expected: dict[str, int] | None = None,
                        max_disparity: int | None = None, device: str = "auto", precision: str = "fp32",
                        optimize: bool = True, compile_model: bool = False) -> StereoPredictor:
        checkpoint: Checkpoint = load_checkpoint(path, expected=expected)
        return cls(checkpoint.build_model(max_disparity=max_disparity), device=device, precision=precision,
                   metadata={**checkpoint.metadata, "path": str(path)}, optimize=optimize,
                   compile_model=compile_model)

    @classmethod
    def from_weights(cls, weights: str, *, k: int | None = None, refinement_levels: int | None = None,
                     **options) -> StereoPredictor:
        """``weights`` as the node's parameter holds it: a checkpoint path, or empty for the
        shipped checkpoint of variant (k, refinement_levels). A path is checked against whichever
        of k and refinement_levels are given. ``options`` as for from_checkpoint."""
        if not weights and (k is None or refinement_levels is None):
            raise ValueError("no weights given: k and refinement_levels choose the shipped checkpoint")
        path = resolve_weights(weights, k=k, refinement_levels=refinement_levels)
        expected = {name: value for name, value in (("k", k), ("refinement_levels", refinement_levels))
                    if value is not None}
        return cls.from_checkpoint(path, expected=expected or None, **options)

    @property
    def minimum_size(self) -> int:
        return self.config.downsample_factor

    @property
    def hint_aware(self) -> bool:
        """Whether the network's refinements take the guide's hints (core/model.py)."""
        return bool(self.config.hints)

    def predict(self, left: np.ndarray, right: np.ndarray, *, color_order: str = "rgb",
                hints: np.ndarray | None = None) -> Prediction:
        """One rectified pair -> Prediction at the input size. See image_to_tensor for inputs."""
        return self.predict_batch([left], [right], color_order=color_order,
                                  hints=None if hints is None else [hints])[0]

    def predict_batch(self, lefts: Sequence[np.ndarray], rights: Sequence[np.ndarray], *,
                      color_order: str = "rgb", input_scale: float = 1.0,
                      hints: Sequence[np.ndarray] | None = None,
                      volume_guide: tuple[float, float] | None = None) -> list[Prediction]:
        """Several pairs of one size in one forward pass (faster per frame on a GPU).

        input_scale < 1 runs the network on the images resized by that factor (area averaging)
        and brings disparity and confidence back to the input size (bilinear), the disparity's
        values times the width ratio: a coarser, faster answer at the input's resolution.
        hints: one (H, W) float32 array per pair, the matcher's disparities in px of the input,
        NaN where it is silent; a hint-aware network refines with them, and ``volume_guide``
        (gain, width) applies them to the cost volume (StereoNet.forward); otherwise unused."""
        disparity, confidence = self.predict_tensors(lefts, rights, color_order=color_order, input_scale=input_scale,
                                                     hints=hints, volume_guide=volume_guide)
        return [Prediction(disparity=d, confidence=c)
                for d, c in zip(disparity.cpu().numpy(), confidence.cpu().numpy())]

    def predict_tensors(self, lefts: Sequence[np.ndarray], rights: Sequence[np.ndarray], *,
                        color_order: str = "rgb", input_scale: float = 1.0,
                        hints: Sequence[np.ndarray] | None = None,
                        volume_guide: tuple[float, float] | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """predict_batch's answers left on the device, for work that follows there (the guide's
        fusion, core/fusion.py): (disparity, confidence), each (B, H, W) float32 on self.device,
        px and probability."""
        if hints is not None and len(hints) != len(lefts):
            raise ValueError(f"need one hint map per pair (got {len(hints)} for {len(lefts)} pairs)")
        if hints is not None and not self.hint_aware and volume_guide is None:
            hints = None  # an unguided network has nowhere to take them
        if input_scale < 1.0:
            return self._predict_scaled(lefts, rights, color_order=color_order, input_scale=input_scale, hints=hints,
                                        volume_guide=volume_guide)
        height, width = self._check_batch(lefts, rights, color_order)
        tensors = [image_to_tensor(image, color_order=color_order) for image in (*lefts, *rights)]
        batch = torch.stack(tensors)
        if self.device.type == "cuda":
            batch = batch.pin_memory()  # page-locked, so the copy below is truly asynchronous
        batch = batch.to(self.device, non_blocking=True)
        batch = pad_to_multiple(batch, self.config.downsample_factor)
        if self.optimize:
            batch = input_transform(batch, dtype=self._dtype, channels_last=self._channels_last)
        left_batch, right_batch = batch.chunk(2, dim=0)
        hint_batch = None if hints is None else self._hint_batch(hints, height, width)
        with torch.inference_mode(), self._autocast():
            output = self._forward(left_batch, right_batch, hint_batch, volume_guide)
        disparity = output["disparity"][:, 0, :height, :width].float()
        confidence = output["confidence"][:, 0, :height, :width].float()
        if self.calibration is not None:
            confidence = self.calibration.apply(confidence)
        return disparity, confidence

    def _check_batch(self, lefts: Sequence[np.ndarray], rights: Sequence[np.ndarray],
                     color_order: str) -> tuple[int, int]:
        """The batch's (height, width), or ValueError naming what is wrong with it."""
        if color_order not in COLOR_ORDERS:
            raise ValueError(f"color_order must be one of {COLOR_ORDERS}, got {color_order!r}")
        if len(lefts) != len(rights) or not lefts:
            raise ValueError(f"need equally many left and right images, at least one (got {len(lefts)} and "
                             f"{len(rights)})")
        shape = lefts[0].shape[:2]
        for index, (left, right) in enumerate(zip(lefts, rights)):
            if left.shape[:2] != right.shape[:2]:
                raise ValueError(f"left and right differ in size: {left.shape[1]}x{left.shape[0]} vs "
                                 f"{right.shape[1]}x{right.shape[0]} (pair {index})")
            if left.shape[:2] != shape:
                raise ValueError(f"all pairs in a batch must have one size; pair {index} is "
                                 f"{left.shape[1]}x{left.shape[0]}, pair 0 {shape[1]}x{shape[0]}")
        height, width = shape
        if height == 0 or width == 0:
            raise ValueError(f"image is empty ({width}x{height})")
        if min(height, width) < self.minimum_size:
            raise ValueError(f"image {width}x{height} is too small: K={self.config.k} needs at least "
                             f"{self.minimum_size} pixels in each dimension")
        return height, width

    def _hint_batch(self, hints: Sequence[np.ndarray], height: int, width: int) -> torch.Tensor:
        """(B, 1, H', W') float32 on the device, padded with NaN (no hint) like the images."""
        for index, hint in enumerate(hints):
            if np.shape(hint) != (height, width):
                raise ValueError(f"hints of shape {np.shape(hint)} do not match the images {width}x{height} "
                                 f"(pair {index})")
        batch = torch.from_numpy(np.stack([np.asarray(hint, dtype=np.float32) for hint in hints]))[:, None]
        return pad_to_multiple(batch.to(self.device), self.config.downsample_factor, value=float("nan"))

    def _predict_scaled(self, lefts: Sequence[np.ndarray], rights: Sequence[np.ndarray], *, color_order: str,
                        input_scale: float, hints: Sequence[np.ndarray] | None = None,
                        volume_guide: tuple[float, float] | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        if not 0.0 < input_scale < 1.0:
            raise ValueError(f"input_scale must be in (0, 1], got {input_scale}")
        height, width = lefts[0].shape[:2]
        small = scaled_views([*lefts, *rights], input_scale)
        size = small[0].shape[1], small[0].shape[0]
        if min(size) < self.minimum_size:
            raise ValueError(f"input_scale {input_scale:g} makes {width}x{height} images {size[0]}x{size[1]}, smaller "
                             f"than the network's {self.minimum_size} pixels")
        ratio = np.float32(width / size[0])
        small_hints = None if hints is None else [scaled_hints(hint, size, 1.0 / ratio) for hint in hints]
        disparity, confidence = self.predict_tensors(small[:len(lefts)], small[len(lefts):], color_order=color_order,
                                                     hints=small_hints, volume_guide=volume_guide)
        if self.device.type == "cpu":  # OpenCV's bilinear, as the figures were measured (torch's differs by ~1e-3)
            def up(maps: torch.Tensor) -> torch.Tensor:
                return torch.from_numpy(np.stack([cv2.resize(m, (width, height), interpolation=cv2.INTER_LINEAR)
                                                  for m in maps.numpy()]))
        else:  # on the device: no round trip through the host
            def up(maps: torch.Tensor) -> torch.Tensor:
                return torch.nn.functional.interpolate(maps[:, None], size=(height, width), mode="bilinear",
                                                       align_corners=False)[:, 0]
        return up(disparity) * ratio, up(confidence)

    def _forward(self, left: torch.Tensor, right: torch.Tensor, hints: torch.Tensor | None = None,
                 volume_guide: tuple[float, float] | None = None) -> dict:
        extra = () if hints is None else (hints,)
        if volume_guide is not None:
            return self.network(left, right, *extra, volume_guide=volume_guide)  # the evaluator's, not compiled
        if self._compiled is not None:
            try:
                return self._compiled(left, right, *extra)
            except Exception as error:  # compilation failed: keep serving with the eager network
                LOGGER.warning("torch.compile failed (%s: %s); running the eager network instead",
                               type(error).__name__, str(error).splitlines()[0] if str(error) else "")
                self._compiled = None
        return self.network(left, right, *extra)

    def _autocast(self):
        if self.precision == "fp32" or self.optimize:  # the fast path holds its weights in the dtype
            return contextlib.nullcontext()
        dtype = torch.float16 if self.precision == "fp16" else torch.bfloat16
        return torch.autocast(device_type=self.device.type, dtype=dtype)

    def describe(self) -> str:
        """One line for logs: variant, parameters, device, precision, weights."""
        parameters = sum(p.numel() for p in self.model.parameters())
        return (f"StereoNet {self.config.variant_name}{' hint-aware' if self.hint_aware else ''} "
                f"(K={self.config.k}, refinement_levels="
                f"{self.config.refinement_levels}, D={self.config.max_disparity}, {parameters / 1e6:.3f} M params) "
                f"on {self.device} in {self.precision}{'' if self.optimize else ' (reference path)'}"
                f"{', compiled' if self._compiled is not None else ''}, "
                f"weights {self.metadata.get('path', 'in memory')}")
