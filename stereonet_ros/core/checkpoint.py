"""One-file checkpoints: config + state_dict + metadata, loaded without unpickling code.

File layout (a plain dict, readable by ``torch.load(path, weights_only=True)``)::

    {"format": "stereonet_ros.checkpoint", "format_version": 1,
     "config": {k, refinement_levels, max_disparity, channels, in_channels[, hints: 1 when hint-aware]},
     "state_dict": {name: tensor},
     "metadata": {str: str | int | float | bool | None | list | dict}}  # data, iterations, metrics...
"""

from __future__ import annotations

import dataclasses
import os
import pathlib
import pickle
import tempfile
from typing import Any

import torch

from stereonet_ros import __version__
from stereonet_ros.core.model import StereoNet, StereoNetConfig

FORMAT = "stereonet_ros.checkpoint"
FORMAT_VERSION = 1
WEIGHTS_DIR = pathlib.Path(__file__).resolve().parents[1] / "weights"

# Fields that change the weights' shapes or meaning; max_disparity does not (the 3D filter is
# convolutional along disparity), so a caller may search a different range with the same weights.
ARCHITECTURE_FIELDS = ("k", "refinement_levels", "channels", "in_channels")


class CheckpointError(ValueError):
    """A checkpoint file that cannot be used: unreadable, unsafe, malformed or the wrong variant."""


@dataclasses.dataclass
class Checkpoint:
    config: StereoNetConfig
    state_dict: dict[str, torch.Tensor]
    metadata: dict[str, Any]
    path: pathlib.Path | None = None

    def build_model(self, *, max_disparity: int | None = None) -> StereoNet:
        """The network with these weights, in eval mode; optionally with another search range."""
        config = self.config if max_disparity is None else dataclasses.replace(self.config, max_disparity=max_disparity)
        model = StereoNet(config)
        try:
            model.load_state_dict(self.state_dict, strict=True)
        except RuntimeError as error:
            raise CheckpointError(f"{self.path or 'checkpoint'}: weights do not fit {config}: {error}") from error
        return model.eval()


def save_checkpoint(path: str | os.PathLike, model: StereoNet, *,
                    metadata: dict[str, Any] | None = None) -> pathlib.Path:
    """Write ``model`` to ``path`` atomically (temporary file + rename), so a crash never leaves a
    half-written checkpoint under the real name. Tensors are stored contiguous, on the CPU, fp32."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "config": model.config.to_dict(),
        "state_dict": {name: tensor.detach().to("cpu").contiguous().clone()
                       for name, tensor in model.state_dict().items()},
        "metadata": {"package_version": __version__, **(metadata or {})},
    }
    descriptor, temporary = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(descriptor)
    try:
        torch.save(payload, temporary)
        os.chmod(temporary, 0o644)  # mkstemp creates 0600; a checkpoint is meant to be shared
        os.replace(temporary, path)
    except BaseException:
        pathlib.Path(temporary).unlink(missing_ok=True)
        raise
    return path


def load_checkpoint(path: str | os.PathLike, *, expected: dict[str, int] | None = None) -> Checkpoint:
    """Read a checkpoint safely (``weights_only=True``) and check it.

    expected: config fields the caller requires (e.g. ``{"k": 3, "refinement_levels": 3}``); any
    disagreement raises CheckpointError naming both values. Files that need arbitrary code to load
    (pickled classes, functions) are refused, never executed.
    """
    path = pathlib.Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path}")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as error:
        raise CheckpointError(f"{path}: refused, the file needs arbitrary code to unpickle (only plain "
                              f"weights are loaded): {str(error).splitlines()[0]}") from error
    except Exception as error:  # torch raises several types for truncated or foreign files
        raise CheckpointError(f"{path}: not a readable torch checkpoint ({type(error).__name__}: {error})") from error
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a stereonet_ros checkpoint (no '{FORMAT}' format marker)")
    if payload.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(f"{path}: checkpoint format version {payload.get('format_version')} is not "
                              f"supported (this package reads version {FORMAT_VERSION})")
    try:
        config = StereoNetConfig.from_dict(payload["config"])
    except (KeyError, TypeError, ValueError) as error:
        raise CheckpointError(f"{path}: invalid config in checkpoint: {error}") from error
    state_dict = payload.get("state_dict")
    if not isinstance(state_dict, dict) or not all(isinstance(v, torch.Tensor) for v in state_dict.values()):
        raise CheckpointError(f"{path}: state_dict missing or not a mapping of tensors")
    for field, wanted in (expected or {}).items():
        if field not in ARCHITECTURE_FIELDS + ("max_disparity",):
            raise ValueError(f"unknown config field {field!r}")
        found = getattr(config, field)
        if int(wanted) != found:
            raise CheckpointError(f"{path}: checkpoint has {field}={found} but {field}={wanted} was requested "
                                  f"(checkpoint variant {config.variant_name})")
    return Checkpoint(config=config, state_dict=state_dict, metadata=dict(payload.get("metadata") or {}), path=path)


def shipped_weights_path(*, k: int, refinement_levels: int) -> pathlib.Path:
    """Where the package keeps the default weights of a variant (present or not)."""
    name = StereoNetConfig(k=k, refinement_levels=refinement_levels).variant_name
    return WEIGHTS_DIR / f"stereonet_{name}.pt"


def resolve_weights(weights: str, *, k: int, refinement_levels: int) -> pathlib.Path:
    """A ``weights`` parameter value to a file: empty = the shipped checkpoint for the variant."""
    if weights:
        return pathlib.Path(weights).expanduser()
    path = shipped_weights_path(k=k, refinement_levels=refinement_levels)
    if not path.is_file():
        shipped = sorted(p.name for p in WEIGHTS_DIR.glob("stereonet_*.pt"))
        raise CheckpointError(f"no shipped weights for k={k}, refinement_levels={refinement_levels} (looked for "
                              f"{path}); shipped: {shipped or 'none'}. Give a checkpoint path in 'weights'.")
    return path


def shipped_or_random_weights(*, k: int, refinement_levels: int, folder: str | os.PathLike,
                              max_disparity: int = 192) -> tuple[pathlib.Path, bool]:
    """The shipped checkpoint of a variant, or, where none ships, an untrained one (seed 0)
    written to ``folder``: enough for timing and for showing the pipeline, never for depth.
    Returns (path, trained)."""
    path = shipped_weights_path(k=k, refinement_levels=refinement_levels)
    if path.is_file():
        return path, True
    torch.manual_seed(0)
    model = StereoNet(StereoNetConfig(k=k, refinement_levels=refinement_levels, max_disparity=max_disparity))
    untrained = pathlib.Path(folder) / f"untrained_{model.config.variant_name}.pt"
    note = "untrained (seed 0): for timing and pipeline checks only"
    return save_checkpoint(untrained, model, metadata={"data": note}), False
