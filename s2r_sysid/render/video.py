"""Video files from RGB frames: mp4 (H.264 through the ffmpeg that ``imageio-ffmpeg``
ships) or GIF (Pillow).

``VideoWriter(path, fps=, size=)`` writes to a temporary file beside ``path`` and renames
it when closed without an error; on an error or Ctrl-C the temporary file is removed and
``path`` is left as it was.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path

import numpy as np

from s2r_sysid.errors import S2RError

#: H.264 speed/size trade-off: ``veryfast`` keeps encoding well behind rendering
X264_PRESET = "veryfast"


class VideoWriter:
    """Frames of ``size = (width, height)`` px at ``fps`` into ``path`` (.mp4 or .gif)."""

    def __init__(self, path, *, fps: float, size: tuple[int, int]):
        self.path = Path(path)
        self.fps = float(fps)
        self.size = (int(size[0]), int(size[1]))
        self.kind = self.path.suffix.lower()
        if self.kind not in (".mp4", ".gif"):
            raise S2RError(f"{self.path}: unknown video type {self.kind!r}; use .mp4 or .gif")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=self.path.parent, prefix=f".{self.path.stem}.", suffix=self.kind)
        os.close(fd)
        self._tmp = Path(tmp)
        self._frames: list = []
        self._gen = None
        self.count = 0
        if self.kind == ".mp4":
            import imageio_ffmpeg

            self._gen = imageio_ffmpeg.write_frames(
                str(self._tmp), self.size, fps=self.fps, codec="libx264", pix_fmt_out="yuv420p", quality=None,
                bitrate=None, macro_block_size=2, ffmpeg_log_level="error",
                output_params=["-preset", X264_PRESET, "-crf", "23"])
            self._gen.send(None)

    def __enter__(self) -> VideoWriter:
        return self

    def __exit__(self, kind, value, tb) -> None:
        if kind is None:
            self.close()
        else:
            self.abort()

    def write(self, frame: np.ndarray) -> None:
        """One ``(height, width, 3)`` uint8 frame."""
        frame = np.ascontiguousarray(frame, dtype=np.uint8)
        if frame.shape != (self.size[1], self.size[0], 3):
            raise ValueError(f"frame: shape {frame.shape}; expected {(self.size[1], self.size[0], 3)}")
        if self._gen is not None:
            self._gen.send(frame)
        else:
            from PIL import Image

            self._frames.append(Image.fromarray(frame).quantize(colors=255, method=Image.Quantize.FASTOCTREE))
        self.count += 1

    def close(self) -> Path:
        """Finish the file and move it to ``path``."""
        if self.count == 0:
            self.abort()
            raise S2RError(f"{self.path}: no frames to write")
        if self._gen is not None:
            self._gen.close()
            self._gen = None
        else:
            first, *rest = self._frames
            first.save(self._tmp, format="GIF", save_all=True, append_images=rest, loop=0,
                       duration=max(20, int(round(1000.0 / self.fps))), optimize=False)
            self._frames = []
        from s2r_sysid.outputs import file_mode

        os.chmod(self._tmp, file_mode(self.path))  # mkstemp made it private
        os.replace(self._tmp, self.path)
        return self.path

    def abort(self) -> None:
        """Stop without a file: the temporary one is removed."""
        if self._gen is not None:
            with contextlib.suppress(Exception):
                self._gen.close()
            self._gen = None
        self._frames = []
        with contextlib.suppress(OSError):
            self._tmp.unlink()


__all__ = ["VideoWriter"]
