"""Encoded images -> frames: headers checked before decoding (a 700-byte JPEG can declare
30000 x 30000), decoded once, a decoder warning taken as an error: libjpeg conceals corrupt
data ("Corrupt JPEG data: 10 extraneous bytes before marker 0xd9") and returns an image,
printing only to stderr, so we read what it prints. `ImageFrames` decodes a camera's aligned
frames lazily.
"""
from __future__ import annotations

import io
import os
import sys
import tempfile
import threading
from collections.abc import Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager

import cv2
import numpy as np

from wp_data.core.images import resize_area_linear
from wp_data.core.profile import MAX_RESIZE
from wp_data.sources.messages import DEPTH_ENCODINGS
from wp_data.sources.payloads import ImagePayload


REDUCED = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4,
           8: cv2.IMREAD_REDUCED_COLOR_8}


# what libjpeg / libpng print when they conceal damage (their warnings, not their errors)
DECODER_WARNINGS = ("Corrupt JPEG data", "Premature end of JPEG file", "Invalid SOS parameters",
                    "Inconsistent progression sequence", "libpng warning", "libpng error")


_STDERR = threading.Lock()


@contextmanager
def decoder_warnings() -> Iterator[list[str]]:
    """The decoder warnings printed to stderr (fd 2) inside the block, filled on exit.

    Anything else printed meanwhile is passed on to stderr afterwards."""
    warnings: list[str] = []
    with _STDERR, tempfile.TemporaryFile() as buf:   # a file, not a pipe: it never fills up
        sys.stderr.flush()
        saved = os.dup(2)
        os.dup2(buf.fileno(), 2)
        try:
            yield warnings
        finally:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)
            buf.seek(0)
            for line in buf.read().decode(errors="replace").splitlines(keepends=True):
                if line.startswith(DECODER_WARNINGS):
                    warnings.append(line.strip())
                else:
                    sys.stderr.write(line)


def decode_image(p: ImagePayload, reduce: int = 1) -> np.ndarray:
    """HxWx3 uint8 RGB (depth: HxW uint16 mm for 16UC1, float32 m for 32FC1); JPEG/PNG at
    1/`reduce` scale.

    Raises ValueError on a corrupt image, including one the decoder only warned about.
    """
    if p.encoding not in ("jpeg", "png"):
        return _decode(p, reduce)
    with decoder_warnings() as warned:
        img = _decode(p, reduce)
    if warned:
        raise ValueError(f"{p.encoding} decoder: {warned[0]}")
    return img


# The largest frame a payload may declare: twice the profile's largest camera resize a side
# (8192 x 8192, 192 MB as RGB). A 700-byte JPEG can declare 30000 x 30000 (2.7 GB to decode).
MAX_IMAGE_PIXELS = (2 * MAX_RESIZE) ** 2


HEADER_BYTES = (4096, 1 << 20)   # a header is read from this prefix, then (EXIF, APP blocks) a longer one


def declared_size(data: bytes | memoryview, encoding: str) -> tuple[int, int] | None:
    """(height, width) a JPEG or PNG header declares, read by PIL's parser without decoding
    pixels; None when no header can be read in the first megabyte (the caller refuses it).
    PIL, not a hand scanner: stray bytes before the frame header or long APP segments first
    must not hide the size from the bomb check. The format's image class is opened directly:
    `Image.open` would apply PIL's own, larger, bomb limit first."""
    from PIL import JpegImagePlugin, PngImagePlugin
    image_class = {"jpeg": JpegImagePlugin.JpegImageFile, "png": PngImagePlugin.PngImageFile}[encoding]
    view = memoryview(data).cast("B")
    for n in HEADER_BYTES:
        try:
            with image_class(io.BytesIO(view[:n])) as im:
                return im.height, im.width
        except Exception:                  # PIL raises several types for a header it cannot read
            if n >= len(view):
                return None
    return None


def check_payload(p: ImagePayload, max_pixels: int = MAX_IMAGE_PIXELS) -> None:
    """Refuse, before any decode, an empty payload or one whose header declares an image
    larger than `max_pixels` (a decompression bomb) or of zero size (ValueError)."""
    n = len(memoryview(p.data).cast("B"))
    if n == 0:
        raise ValueError(f"empty {p.encoding} payload (0 bytes)")
    size = declared_size(p.data, p.encoding)
    if size is None:                             # never decode what declares no size: it may be a bomb
        raise ValueError(f"cannot read the {p.encoding} header ({n} bytes): not decoded")
    h, w = size
    if h * w == 0 or h * w > max_pixels:
        side = int(max_pixels ** 0.5)
        raise ValueError(f"{p.encoding} header declares {w}x{h} in {n} bytes: over the limit of "
                         f"{max_pixels / 1e6:.0f} megapixels ({side}x{side}), not decoded (a decompression bomb?)"
                         if h * w else f"{p.encoding} header declares an empty {w}x{h} image")


def _decode(p: ImagePayload, reduce: int = 1) -> np.ndarray:
    if p.encoding in ("jpeg", "png"):
        check_payload(p)
        try:
            img = cv2.imdecode(np.frombuffer(p.data, np.uint8), REDUCED[reduce])
        except cv2.error as e:                   # e.g. an empty buffer: an assertion, not None
            raise ValueError(f"cannot decode {p.encoding} image ({len(p.data)} bytes): {e.err}") from None
        if img is None:
            raise ValueError(f"cannot decode {p.encoding} image ({len(p.data)} bytes)")
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    buf = np.frombuffer(p.data, np.uint8)
    pixel_bytes = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1, "16UC1": 2, "32FC1": 4}[p.encoding]
    if p.height * p.step > buf.size or p.step < p.width * pixel_bytes:
        raise ValueError(f"{p.encoding} image {p.width}x{p.height} step {p.step} "
                         f"needs {p.height * p.step} bytes, has {buf.size}")
    px = buf[: p.height * p.step].reshape(p.height, p.step)[:, : p.width * pixel_bytes]
    if p.encoding in DEPTH_ENCODINGS:
        order = ">" if p.bigendian else "<"
        kind = f"{order}u2" if p.encoding == "16UC1" else f"{order}f4"
        return px.copy().view(kind).astype(kind[1:]).reshape(p.height, p.width)
    px = px.reshape(p.height, p.width, pixel_bytes)      # one byte per channel
    if p.encoding == "mono8":
        return np.repeat(px, 3, axis=2)
    if p.encoding.startswith("bgr"):
        return np.ascontiguousarray(px[:, :, 2::-1])
    return np.ascontiguousarray(px[:, :, :3])


class FrameDecodeError(ValueError):
    def __init__(self, index: int, message: str):
        super().__init__(message)
        self.index = index


class ImageFrames(Sequence):
    """A camera's frames, still encoded; indexing decodes one, `decode_many` decodes a batch.

    Decoding waits until alignment knows which frames it keeps, so each needed frame is
    decoded once and the rest never are. cv2 releases the GIL, so a thread pool uses
    every core.
    """

    def __init__(self, payloads: Sequence[ImagePayload]):
        self.payloads = payloads            # a list, or SpilledPayloads read back from disk

    def __len__(self) -> int:
        return len(self.payloads)

    def __getitem__(self, i):  # type: ignore[override]
        if isinstance(i, slice):
            return ImageFrames(self.payloads[i])
        return decode_image(self.payloads[i])

    def decode_many(self, indices: Sequence[int], resize: tuple[int, int] | None = None,
                    flip: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Frames at `indices` decoded, resized to (height, width), rotated 180 deg if `flip`.
        Depth is resized nearest-neighbour: averaging would invent depths across edges and holes.

        Returns (frames [n, ...], decoded (height, width) of each frame before resizing [n, 2]),
        so a caller can tell a size change even when resizing hides it. A JPEG that is at
        least twice the target size is decoded at 1/2, 1/4 or 1/8 scale (libjpeg's DCT
        scaling: much faster than a full decode and a large resize).
        """
        reduce = self._reduction(indices[0], resize)
        decoded = np.zeros((len(indices), 2), np.int64)

        def one(j: int) -> np.ndarray:
            try:
                img = _decode(self.payloads[indices[j]], reduce)
            except ValueError as e:
                raise FrameDecodeError(j, str(e)) from None
            decoded[j] = img.shape[:2]
            if resize is not None and img.shape[:2] != tuple(resize):
                img = resize_area_linear(img, resize, nearest=img.dtype != np.uint8)
            return img[::-1, ::-1] if flip else img

        with decoder_warnings() as warned:    # one capture for the batch; the bad frame is found below
            first = one(0)
            out = np.empty((len(indices),) + first.shape, first.dtype)
            out[0] = first

            def into(j: int) -> None:
                img = one(j)
                if img.shape == first.shape:
                    out[j] = img
            rest = range(1, len(indices))
            if len(indices) < 8:
                for j in rest:
                    into(j)
            else:
                with ThreadPoolExecutor(max_workers=min(8, os.cpu_count() or 1)) as pool:
                    list(pool.map(into, rest))
        if warned:
            self._raise_warned(indices, reduce, warned[0])
        return out, decoded

    def _raise_warned(self, indices: Sequence[int], reduce: int, first: str) -> None:
        """Decode one by one to name the frame the decoder warned about."""
        for j, i in enumerate(indices):
            try:
                decode_image(self.payloads[i], reduce)
            except ValueError as e:
                raise FrameDecodeError(j, str(e)) from None
        raise FrameDecodeError(0, f"decoder warning in this batch: {first}")

    def source_size(self, i: int) -> tuple[int, int]:
        """(height, width) of frame i as recorded."""
        return payload_size(self.payloads[i])

    def _reduction(self, i: int, resize: tuple[int, int] | None) -> int:
        p = self.payloads[i]
        if resize is None or p.encoding != "jpeg":
            return 1
        h, w = payload_size(p)
        for r in (8, 4, 2):
            if h // r >= resize[0] and w // r >= resize[1]:
                return r
        return 1


def payload_size(p: ImagePayload) -> tuple[int, int]:
    """(height, width) of an image without decoding its pixels."""
    if p.encoding not in ("jpeg", "png"):
        return p.height, p.width
    check_payload(p)
    return declared_size(p.data, p.encoding)
