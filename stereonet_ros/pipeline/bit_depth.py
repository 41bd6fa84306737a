"""The bit depth of 16-bit inputs (mono16, 16UC1, 16-bit PNG): a 10-, 12- or 14-bit sensor's
driver publishes values up to 2^bits - 1, not 65535, and the network, the guide's matcher, the
adaptation and the point colours all read uint16 as 0..65535. So each frame's 16-bit images are
stretched to the 16-bit full scale here, once (StereoPipeline.prepare), and every consumer sees
the range an 8-bit camera gives it: a 12-bit value v becomes v * 65535 / 4095, and an 8-bit
camera's value v8 published as 12 bits (v8 * 4095 / 255) reaches the network as v8 / 255.

``input_bit_depth`` (the parameter): 1..16 the sensor's bits (values above 2^bits - 1 saturate
at white); 0 (auto, the default) the smallest of 10, 12, 14 and 16 bits that holds the largest
value seen so far in the stream, in either image:
- 10/12/14/16 are the depths drivers unpack into mono16 (GenICam's Mono10/12/14/16); a source
  that fills the top bits (MSB-aligned, or a true 16-bit one) reaches above 16383 at its first
  bright pixel and is left as it is.
- 8 is no candidate: a driver picks a 16-bit encoding for more than 8 bits, and a dark frame of a
  12-bit camera (all below 256) would be brightened 16 times. Under-estimated at the start of a
  dark stream, the gain is at most 4 times the right one, and never clips (the depth holds the
  largest value).
- It never falls: a dark frame after a bright one keeps the scale, so an exposure change stays
  an exposure change; the depth rises at the first frame with a value above it.
8-bit and float images are not touched.
"""

from __future__ import annotations

import functools

import numpy as np

AUTO = 0
AUTO_DEPTHS = (10, 12, 14, 16)
FULL_SCALE = np.iinfo(np.uint16).max


@functools.lru_cache(maxsize=16)
def full_scale_table(bits: int) -> np.ndarray:
    """(65536,) uint16: a ``bits``-bit value -> the same brightness at 16 bits (rounded); values
    above 2^bits - 1 saturate at 65535. A table: one gather a pixel (np.take: 1.2 ms a 960x540
    image on a Zen 3 core), exact, any channel count."""
    scale = FULL_SCALE / (2.0 ** bits - 1.0)
    return np.minimum(np.rint(np.arange(FULL_SCALE + 1, dtype=np.float64) * scale), FULL_SCALE).astype(np.uint16)


class InputBitDepth:
    """One stream's 16-bit inputs brought to full scale (module docstring). ``bits``: 0 = auto,
    else 1..16."""

    def __init__(self, bits: int = AUTO) -> None:
        if isinstance(bits, bool) or not isinstance(bits, int) or not 0 <= bits <= 16:
            raise ValueError(f"input_bit_depth must be 0 (auto) or the sensor's bits, 1..16; got {bits!r}")
        self.bits = bits
        self.largest = 0  # the largest 16-bit value seen so far (auto)
        self.current: int | None = bits or None  # the depth the last 16-bit frame was read at (None: none yet)

    def normalise(self, *images: np.ndarray) -> tuple[np.ndarray, ...]:
        """The images of one frame (a pair: the same scale for both, the matcher compares them),
        uint16 ones at 16-bit full scale; the others, and all of them at 16 bits, as they are."""
        deep = [image for image in images if image.dtype == np.uint16]
        if not deep:
            return images
        bits = self.bits
        if bits == AUTO:
            self.largest = max(self.largest, *(int(image.max()) for image in deep))
            bits = next(depth for depth in AUTO_DEPTHS if self.largest < 2 ** depth)
        self.current = bits
        if bits == 16:
            return images
        table = full_scale_table(bits)
        return tuple(np.take(table, image) if image.dtype == np.uint16 else image for image in images)
