"""torch Datasets for training and evaluation: the synthetic generator and real benchmark folders.

Every sample is a dict of tensors:
  left, right: (3, H, W) float32 in [-1, 1] (the paper's normalisation), RGB;
  disparity: (1, H, W) float32 pixels of the left view, NaN where there is no ground truth;
  disparity_right: (1, H, W) the right view's, when the source has it (else absent);
  valid_noc: (1, H, W) bool, non-occluded pixels with ground truth, when known;
  name: str.
"""

from __future__ import annotations

import numpy as np
import torch
from torch.utils.data import Dataset

from stereonet_ros.data.synthetic import SceneConfig, generate_pair, photometric_augment


def to_network_tensor(image: np.ndarray) -> torch.Tensor:
    """(H, W, 3) or (H, W) uint8 -> (3, H, W) float32 in [-1, 1]."""
    if image.ndim == 2:
        image = np.repeat(image[..., None], 3, axis=2)
    return torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1).float() / 127.5 - 1.0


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
        return {"left": to_network_tensor(left), "right": to_network_tensor(right),
                "disparity": disparity_tensor(pair.disparity_left),
                "disparity_right": disparity_tensor(pair.disparity_right),
                "valid_noc": torch.from_numpy(valid)[None], "name": f"synthetic_{self.seed + int(index)}"}


def swap_and_flip(batch: dict) -> dict:
    """The same scene seen from the right camera, mirrored: left' = flip(right), right' = flip(left),
    disparity' = flip(right disparity). Lets one pair train with both disparity maps (paper 3.4)."""
    flip = lambda t: torch.flip(t, dims=[-1])  # noqa: E731
    return {"left": flip(batch["right"]), "right": flip(batch["left"]), "disparity": flip(batch["disparity_right"])}
