"""Video files from frames: MP4 (H.264 through imageio-ffmpeg's bundled ffmpeg) or GIF (Pillow through imageio).

Written atomically like every output of the project: the encoder writes a temp file in the target directory; only
a completed video is fsynced and renamed onto the final name (a crash or Ctrl-C leaves no half video). MP4 frames
are streamed to ffmpeg; a GIF is assembled in memory at close (palette images), so prefer MP4 for long clips.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np

from common.store.atomic import TMP_SUFFIX, fsync_dir

FORMATS = (".mp4", ".gif")


class VideoError(ValueError):
    """Unsupported file type or frame size."""


class VideoWriter:
    """``with VideoWriter(path, fps) as w: w.append(frame [H, W, 3] uint8)``; ``w.frames`` counts them."""

    def __init__(self, path: str | Path, fps: float) -> None:
        self.path = Path(path)
        self.kind = self.path.suffix.lower()
        if self.kind not in FORMATS:
            raise VideoError(f"video '{self.path}': unsupported type '{self.path.suffix}' (use .mp4 or .gif)")
        self.fps = float(fps)
        self.frames = 0
        self.size: tuple[int, int] | None = None  # (width, height)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(
            dir=self.path.parent, prefix=f".{self.path.name}.", suffix=TMP_SUFFIX + self.kind
        )  # ffmpeg picks the container by extension
        os.close(fd)
        self.tmp = Path(tmp)
        self._writer: Any = None
        self._gif: list[Any] = []

    def append(self, frame: np.ndarray) -> None:
        f = np.ascontiguousarray(frame, dtype=np.uint8)
        if f.ndim != 3 or f.shape[2] != 3:
            raise VideoError(f"frame shape {f.shape}: expected [H, W, 3]")
        h, w = f.shape[:2]
        if self.size is None:
            if self.kind == ".mp4" and (w % 2 or h % 2):
                raise VideoError(f"MP4 (H.264, yuv420p) needs an even width and height, got {w}x{h}")
            self.size = (w, h)
            if self.kind == ".mp4":
                import imageio.v2 as iio

                # macro_block_size=1: keep the exact size (imageio-ffmpeg would otherwise pad to 16)
                self._writer = iio.get_writer(
                    str(self.tmp),
                    format="FFMPEG",
                    mode="I",
                    fps=self.fps,
                    codec="libx264",
                    pixelformat="yuv420p",
                    quality=7,
                    macro_block_size=1,
                    ffmpeg_log_level="error",
                )
        elif (w, h) != self.size:
            raise VideoError(f"frame {self.frames}: size {w}x{h} != {self.size[0]}x{self.size[1]}")
        if self.kind == ".mp4":
            self._writer.append_data(f)
        else:
            from PIL import Image

            self._gif.append(Image.fromarray(f).quantize(colors=256, method=Image.Quantize.MEDIANCUT))
        self.frames += 1

    def close(self) -> Path:
        """Finish the file and move it onto its final name; returns the path."""
        if self.frames == 0:
            self.abort()
            raise VideoError(f"video '{self.path}': no frames")
        if self.kind == ".mp4":
            self._writer.close()
        else:
            first, rest = self._gif[0], self._gif[1:]
            first.save(
                self.tmp,
                format="GIF",
                save_all=True,
                append_images=rest,
                loop=0,
                duration=int(round(1000.0 / self.fps)),
                disposal=1,
            )
            self._gif = []
        with open(self.tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.chmod(self.tmp, 0o644)
        os.replace(self.tmp, self.path)
        fsync_dir(self.path.parent)
        return self.path

    def abort(self) -> None:
        if self._writer is not None:
            try:
                self._writer.close()
            except Exception:  # the temp goes anyway
                pass
        self._gif = []
        self.tmp.unlink(missing_ok=True)

    def __enter__(self) -> VideoWriter:
        return self

    def __exit__(self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None) -> None:
        if et is None:
            self.close()
        else:
            self.abort()


def read_video(path: str | Path) -> tuple[int, tuple[int, int]]:
    """(frame count, (width, height)) of a written video, decoded back (tests, and a check after writing)."""
    p = Path(path)
    if p.suffix.lower() == ".gif":
        from PIL import Image

        with Image.open(p) as im:
            return int(getattr(im, "n_frames", 1)), (int(im.width), int(im.height))
    import imageio.v2 as iio

    reader: Any = iio.get_reader(str(p), format="FFMPEG")
    try:
        n = 0
        for _ in reader:
            n += 1  # decode every frame: the count in the container header can be an estimate
        w, h = reader.get_meta_data()["size"]
    finally:
        reader.close()
    return n, (int(w), int(h))
