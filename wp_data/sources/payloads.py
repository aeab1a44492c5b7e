"""Images kept encoded: an `ImagePayload` per message, spilled to disk as a reader goes by
(`SpilledPayloads`), so a long recording's images never sit in memory; decoded only once
alignment has chosen the frames it needs (wp_data.sources.image_decode).
"""
from __future__ import annotations

import base64
import os
import tempfile
from array import array
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from wp_data.core.episode import SourceError
from wp_data.sources.messages import IMAGE_TYPES, RAW_ENCODINGS, canonical_type, get_field


@dataclass(frozen=True)
class ImagePayload:
    """An image as recorded: compressed bytes (`encoding` jpeg/png) or raw pixel rows."""
    data: Any            # bytes / memoryview / uint8 ndarray
    encoding: str
    height: int = 0
    width: int = 0
    step: int = 0
    bigendian: bool = False


def image_payload(msg: Any, msgtype: str, topic: str) -> ImagePayload:
    """The undecoded image of an Image / CompressedImage message (checks the encoding)."""
    t = canonical_type(msgtype)
    if t not in IMAGE_TYPES:
        raise SourceError(f"type {msgtype} is not an image type (sensor_msgs/Image, CompressedImage)",
                          topic=topic)
    data = get_field(msg, "data")
    if isinstance(data, str):        # JSON carries bytes as base64
        data = base64.b64decode(data)
    if t == "sensor_msgs/CompressedImage":
        fmt = str(get_field(msg, "format")).lower()
        # ROS image_transport writes e.g. "rgb8; jpeg compressed bgr8"; plain "jpeg" elsewhere.
        if "compresseddepth" in fmt.replace(" ", ""):
            raise SourceError(f"compressedDepth images ({fmt!r}) are not supported", topic=topic)
        for codec in ("jpeg", "jpg", "png"):
            if codec in fmt:
                return ImagePayload(data, "png" if codec == "png" else "jpeg")
        raise SourceError(f"CompressedImage format {fmt!r} is not supported (jpeg, png)", topic=topic)
    if t == "sensor_msgs/Image":
        enc = str(get_field(msg, "encoding"))
        if enc not in RAW_ENCODINGS:
            raise SourceError(f"Image encoding {enc!r} is not supported ({', '.join(sorted(RAW_ENCODINGS))})",
                              topic=topic)
        return ImagePayload(data, enc, int(get_field(msg, "height")), int(get_field(msg, "width")),
                            int(get_field(msg, "step")), bool(get_field(msg, "is_bigendian")))


class SpilledPayloads(Sequence):
    """Image payloads in an unlinked temp file (under TMPDIR), read back one at a time.

    A 30-minute recording of two JPEG cameras holds ~100k images (GBs): only each image's
    offset, length and header (encoding, size) stay in memory. Reads use `os.pread`, so the
    decode thread pool shares the file; slices share it too, and the file goes with the
    last of them.
    """

    def __init__(self) -> None:
        self._file = tempfile.TemporaryFile(prefix="wp_data_images_", buffering=0)
        self._end = 0
        self._offsets, self._lengths, self._head_of = array("q"), array("q"), array("l")
        self._heads: list[tuple] = []          # distinct (encoding, height, width, step, bigendian)
        self._head_ids: dict[tuple, int] = {}

    def append(self, p: ImagePayload) -> None:
        view = memoryview(p.data).cast("B")
        self._offsets.append(self._end)
        self._lengths.append(len(view))
        fd = self._file.fileno()
        while view:                                   # os.write may write less than asked
            view = view[os.write(fd, view):]
        self._end += self._lengths[-1]
        head = (p.encoding, p.height, p.width, p.step, p.bigendian)
        k = self._head_ids.setdefault(head, len(self._heads))
        if k == len(self._heads):
            self._heads.append(head)
        self._head_of.append(k)

    def __len__(self) -> int:
        return len(self._offsets)

    def __getitem__(self, i):  # type: ignore[override]
        if isinstance(i, slice):
            return self._view(self._offsets[i], self._lengths[i], self._head_of[i])
        data = os.pread(self._file.fileno(), self._lengths[i], self._offsets[i])
        return ImagePayload(data, *self._heads[self._head_of[i]])

    def take(self, indices) -> "SpilledPayloads":
        """The payloads at `indices`, in that order (a timestamp repair sorts or drops), same file."""
        idx = [int(i) for i in indices]
        return self._view(*(array(a.typecode, (a[i] for i in idx))
                            for a in (self._offsets, self._lengths, self._head_of)))

    def _view(self, offsets, lengths, head_of) -> "SpilledPayloads":
        view = SpilledPayloads.__new__(SpilledPayloads)
        view._file, view._end, view._heads = self._file, self._end, self._heads
        view._offsets, view._lengths, view._head_of = offsets, lengths, head_of
        return view

    def sizes(self) -> list[tuple[int, int]]:
        """(height, width) of each raw image as its message declares it ((0, 0): compressed)."""
        return [self._heads[h][1:3] for h in self._head_of]
