"""Model surgery before training: a variant started from another variant's trained layers
(--init-from), and refinement networks started afresh (--reinit-refinement)."""

from __future__ import annotations

import math

import torch

from stereonet_ros.core.model import StereoNet, StereoNetConfig
from stereonet_ros.training.train.steps import TrainingError

REINIT_SEED = 12345  # the refinement networks' fresh weights are the same in every run and on every rank


def reinitialise_refinement(model: StereoNet) -> None:
    """Fresh refinement networks: new weights, and batch norm at its initial running statistics
    (mean 0, variance 1), which the trainer then keeps frozen, so each acts as a learnt affine map.

    The weights are drawn from a generator of their own: torch's global one (the trainer's data
    and dropout-free steps draw from it) is left as it was."""
    generator = torch.Generator().manual_seed(REINIT_SEED)
    for refinement in model.refinements:
        for module in refinement.modules():
            if isinstance(module, torch.nn.modules.batchnorm._BatchNorm):
                module.reset_running_stats()
            for name, parameter in module.named_parameters(recurse=False):
                with torch.no_grad():
                    parameter.copy_(_fresh_parameter(module, name, parameter, generator))


def _fresh_parameter(module: torch.nn.Module, name: str, parameter: torch.Tensor,
                     generator: torch.Generator) -> torch.Tensor:
    """What ``module.reset_parameters()`` would draw for ``name``, from ``generator`` (on the CPU:
    the same values wherever the model lives), in the order it draws them."""
    fresh = torch.empty(parameter.shape, dtype=parameter.dtype)
    if isinstance(module, torch.nn.modules.batchnorm._BatchNorm):
        return fresh.fill_(1.0 if name == "weight" else 0.0)
    if not isinstance(module, torch.nn.modules.conv._ConvNd):
        raise TypeError(f"no fresh initialisation for {type(module).__name__}.{name}")
    if name == "weight":
        return torch.nn.init.kaiming_uniform_(fresh, a=math.sqrt(5), generator=generator)
    fan_in, _ = torch.nn.init._calculate_fan_in_and_fan_out(module.weight)
    bound = 1 / math.sqrt(fan_in) if fan_in > 0 else 0.0
    return torch.nn.init.uniform_(fresh, -bound, bound, generator=generator)


def initialise_from_other_variant(model: StereoNet, source_config: StereoNetConfig,
                                  source_state: dict[str, torch.Tensor]) -> list[str]:
    """Copy into ``model`` the layers it shares with a trained network of another variant.

    The feature network's first min(K, K') downsampling convolutions, its residual blocks and
    output, and the whole cost filter have the same shapes in every variant. Refinement networks
    are matched from the finest scale up (the full-resolution one to the full-resolution one);
    a target with more levels than the source reuses the source's coarsest for its extra ones.
    Returns the names of the target tensors left at their fresh initialisation.
    """
    if source_config.channels != model.config.channels or source_config.in_channels != model.config.in_channels:
        raise TrainingError(f"--init-from: channels {source_config.channels}/{source_config.in_channels} differ from "
                         f"{model.config.channels}/{model.config.in_channels}; no layer can be shared")
    source_levels, target_levels = source_config.refinement_levels, model.config.refinement_levels

    def source_name(name: str) -> str | None:
        parts = name.split(".")
        if parts[0] == "features" and parts[1] == "downsample":
            return name if int(parts[2]) < source_config.k else None
        if parts[0] == "refinements":
            if source_levels == 0:
                return None
            from_finest = target_levels - 1 - int(parts[1])
            parts[1] = str(max(source_levels - 1 - from_finest, 0))
            return ".".join(parts)
        return name

    state = model.state_dict()
    fresh = []
    for name, tensor in state.items():
        origin = source_name(name)
        if origin is not None and origin in source_state and source_state[origin].shape == tensor.shape:
            state[name] = source_state[origin].clone()
        else:
            fresh.append(name)
    model.load_state_dict(state)
    return fresh
