"""One writer of pictures for ``evgrasp show`` and ``evgrasp predict --render``: a video (OpenCV)
when the output's extension is one of :data:`VIDEO_CODECS`, else a folder of
``frame_NNNNNN.png``, appearing only when complete, as every output does
(:func:`evgrasp.utils.atomic_output`). OpenCV is imported when the first picture is written, so
the extension table costs nothing to the commands that only name it in their help."""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING

from evgrasp.errors import EvgraspError
from evgrasp.utils import atomic_output, join_or

if TYPE_CHECKING:
    import numpy as np

#: video extension -> OpenCV fourcc of the codec written there
VIDEO_CODECS = {".mp4": "mp4v", ".avi": "MJPG", ".mkv": "mp4v"}


def is_video(path: str | os.PathLike) -> bool:
    """Whether pictures written to ``path`` make a video (else a folder of PNGs)."""
    return Path(path).suffix.lower() in VIDEO_CODECS


def video_choices(sep: str | None = None) -> str:
    """The video extensions for a help text: ``".mp4, .avi or .mkv"``, or joined by ``sep``."""
    return join_or(VIDEO_CODECS) if sep is None else sep.join(VIDEO_CODECS)


class FrameWriter:
    """BGR images to ``path``: a video at ``fps`` for a :data:`VIDEO_CODECS` extension, else
    ``path/frame_NNNNNN.png`` (NNNNNN: the ``index`` given to :meth:`write`, else the count).

    Nothing appears at ``path`` until :meth:`close` after a successful run (the video is made
    in a temporary file beside it, the PNGs in a temporary folder); ``force`` replaces an
    existing ``path``, a folder included. Use it as a context manager (closed as failed when
    the block raises) or call :meth:`close` with ``ok``.
    """

    #: the message (after ``PATH: ``) when an image cannot be written as PNG
    png_error = "cannot write PNG images there"
    #: the message when a video is closed without a single image
    empty_video_error = "no frames to write; no video written"

    def __init__(self, path: str | os.PathLike, fps: float, force: bool = False):
        self.path = Path(path)
        self.fps = float(fps)
        self.count = 0
        self.is_video = is_video(self.path)
        self._atomic = atomic_output(self.path, force=force)
        self._tmp = self._atomic.__enter__()
        self._writer = None
        # OpenCV picks the container by the file name's extension
        self._video_tmp = (self._tmp.with_name(self._tmp.name + self.path.suffix)
                           if self.is_video else None)
        if not self.is_video:
            self._tmp.mkdir()

    def write(self, image: np.ndarray, index: int | None = None) -> None:
        """Add one BGR uint8 image (H, W, 3); ``index`` numbers its PNG."""
        import cv2

        if self.is_video:
            if self._writer is None:
                codec = cv2.VideoWriter_fourcc(*VIDEO_CODECS[self.path.suffix.lower()])
                h, w = image.shape[:2]
                self._writer = cv2.VideoWriter(os.fspath(self._video_tmp), codec, self.fps, (w, h))
                if not self._writer.isOpened():
                    self._abort()
                    raise EvgraspError(f"{self.path}: OpenCV cannot write this video format")
            self._writer.write(image)
        else:
            name = f"frame_{self.count if index is None else index:06d}.png"
            if not cv2.imwrite(os.fspath(self._tmp / name), image):
                raise EvgraspError(f"{self.path}: {self.png_error}")
        self.count += 1

    def _abort(self) -> None:
        if self._writer is not None:
            self._writer.release()
            self._writer = None
        if self._video_tmp is not None and self._video_tmp.exists():
            self._video_tmp.unlink()

    def close(self, ok: bool = True) -> None:
        """Publish what was written (``ok``) or discard it."""
        if self._atomic is None:
            return
        try:
            if self._writer is not None:
                self._writer.release()
                self._writer = None
            if ok and self.is_video:
                if self.count == 0:
                    raise EvgraspError(f"{self.path}: {self.empty_video_error}")
                os.replace(self._video_tmp, self._tmp)
        except BaseException:
            ok = False
            raise
        finally:
            self._abort()
            atomic, self._atomic = self._atomic, None
            if ok:
                atomic.__exit__(None, None, None)
            else:
                try:
                    atomic.__exit__(EvgraspError, EvgraspError("aborted"), None)
                except EvgraspError:
                    pass

    def __enter__(self) -> FrameWriter:
        return self

    def __exit__(self, exc_type, *rest) -> None:
        self.close(ok=exc_type is None)
