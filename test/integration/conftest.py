"""Fixtures shared by the integration tests (bags, replay, fleet)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest


@pytest.fixture(scope="module")
def pairs(tmp_path_factory) -> list[tuple[str, object, object]]:
    """Three small rectified grey pairs on disk, (name, left PNG, right PNG): smoothed noise
    (64 x 96), the right view the left shifted by 4, 5 and 6 px, for bags the tests write."""
    folder = tmp_path_factory.mktemp("pairs")
    rng = np.random.default_rng(1)
    result = []
    for index in range(3):
        left = cv2.GaussianBlur(rng.integers(0, 256, (64, 96), dtype=np.uint8), (3, 3), 0)
        paths = [folder / f"p{index}_left.png", folder / f"p{index}_right.png"]
        cv2.imwrite(str(paths[0]), left)
        cv2.imwrite(str(paths[1]), np.roll(left, -4 - index, axis=1))
        result.append((f"p{index}", *paths))
    return result
