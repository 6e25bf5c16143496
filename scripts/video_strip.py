"""A contact sheet of a video: N evenly spaced frames (from 10 % in), half size, 3 a row, as one PNG.

    python scripts/video_strip.py walk.mp4 walk_strip.png [N]

For results pages: the gait of a rendered policy (`adp play ... --video`) at a glance.
"""

from __future__ import annotations

import sys

import imageio.v3 as iio
import numpy as np


def strip(video: str, out: str, n: int = 6) -> list[int]:
    frames = iio.imread(video)  # [F, H, W, 3]
    idx = np.linspace(len(frames) * 0.1, len(frames) - 1, n).astype(int)
    tiles = [frames[i][::2, ::2] for i in idx]
    pad = (-len(tiles)) % 3
    tiles += [np.zeros_like(tiles[0])] * pad
    rows = [np.concatenate(tiles[i : i + 3], axis=1) for i in range(0, len(tiles), 3)]
    iio.imwrite(out, np.concatenate(rows, axis=0))
    return [int(i) for i in idx]


if __name__ == "__main__":
    frames = strip(sys.argv[1], sys.argv[2], int(sys.argv[3]) if len(sys.argv) > 3 else 6)
    print(f"{sys.argv[2]}: frames {frames}")
