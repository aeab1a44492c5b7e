"""ROS messages -> numpy: images, vectors, text and header stamps, without ROS.

Works on decoded messages from any of our readers: mcap_ros2 dynamic classes, rosbags
dataclasses (ROS 1 and ROS 2) and JSON messages (dicts, read by `get_field`); Foxglove /
protobuf messages arrive converted to their ROS type's fields (sources/foxglove.py). Type
names are compared in their ROS 1 spelling (`sensor_msgs/Image`), so `sensor_msgs/msg/Image`
and `sensor_msgs/Image` are the same type, and so is `foxglove.RawImage as sensor_msgs/Image`.

Images are kept as `ImagePayload` (still encoded) until alignment has chosen which frames
it needs, then decoded once by `decode_image`. A reader spills them to disk as they go by
(`SpilledPayloads`), so a long recording's images never sit in memory. A decoder warning is an error: libjpeg
conceals corrupt data ("Corrupt JPEG data: 10 extraneous bytes before marker 0xd9") and
returns an image, printing only to stderr, so we read what it prints.
"""
from __future__ import annotations

import base64
import io
import os
import re
import sys
import tempfile
import threading
from array import array
from collections.abc import Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from wp_data.core.images import resize_area_linear
from wp_data.core.episode import SourceError
from wp_data.core.profile import MAX_RESIZE

IMAGE_TYPES = {"sensor_msgs/Image", "sensor_msgs/CompressedImage"}
RAW_ENCODINGS = {"rgb8", "bgr8", "rgba8", "bgra8", "mono8", "16UC1", "32FC1"}
# depth images as REP 118 has them: 16UC1 in millimetres, 32FC1 in metres (0 / NaN: no reading)
DEPTH_ENCODINGS = {"16UC1", "32FC1"}
TEXT_TYPES = {"std_msgs/String"}
# Where the numbers live in each known vector type (field paths are tried under it too).
DEFAULT_FIELD = {
    "sensor_msgs/JointState": "position",
    "geometry_msgs/PoseStamped": "pose",
    "geometry_msgs/TwistStamped": "twist",
    "geometry_msgs/Twist": "",
    "geometry_msgs/Pose": "",
    "std_msgs/Float32MultiArray": "data",
    "std_msgs/Float64MultiArray": "data",
    "std_msgs/Float32": "data",
    "std_msgs/Float64": "data",
    "sensor_msgs/Joy": "axes",
    "nav_msgs/Odometry": "pose.pose",      # a path like "position" is tried under pose.pose
}
VECTOR_TYPES = set(DEFAULT_FIELD)
# nav_msgs/Odometry's default reading ("planar"): a mobile base on the floor, its pose as
# x, y, yaw (from the quaternion) and its velocity in the base frame as linear.x, .y, angular.z
ODOMETRY = "nav_msgs/Odometry"
PLANAR_NAMES = ["base_x", "base_y", "base_yaw", "base_vx", "base_vy", "base_wz"]


def canonical_type(msgtype: str) -> str:
    """`pkg/msg/Name` and `pkg/Name` -> `pkg/Name`; `<schema> as pkg/Name` (a Foxglove or
    JSON schema read as a ROS type) -> `pkg/Name`."""
    msgtype = msgtype.rpartition(" as ")[2]
    parts = msgtype.split("/")
    return f"{parts[0]}/{parts[-1]}" if len(parts) == 3 and parts[1] == "msg" else msgtype


def kind_of(msgtype: str) -> str | None:
    """"image", "vector", "text", or None for a type we only read by field path."""
    t = canonical_type(msgtype)
    if t in IMAGE_TYPES:
        return "image"
    if t in VECTOR_TYPES:
        return "vector"
    if t in TEXT_TYPES:
        return "text"
    return None


IMAGE_WORDS = re.compile(r"image|video", re.I)
NOT_IMAGE_WORDS = re.compile(r"camera_?info|calibration|annotation", re.I)


def image_like(msgtype: str, topic: str) -> bool:
    """A topic that looks like a camera by its type or name, readable or not (an unsupported
    image type must be said, not silently left out of a profile)."""
    if kind_of(msgtype) == "image":
        return True
    said = f"{msgtype} {topic}"
    return bool(IMAGE_WORDS.search(said)) and not NOT_IMAGE_WORDS.search(said)


@dataclass
class TopicInfo:
    """One topic of a recording as its container describes it (no payload decoded)."""
    topic: str
    msgtype: str
    message_encoding: str
    schema_encoding: str
    count: int = 0
    first_ns: int | None = None
    last_ns: int | None = None
    unsupported: str | None = None   # why its payloads cannot be decoded, if so


def get_field(obj: Any, name: str) -> Any:
    """A field of a decoded message: attribute (ROS classes) or key (JSON dicts)."""
    return obj[name] if isinstance(obj, dict) else getattr(obj, name)


def has_header(msg: Any) -> bool:
    try:
        get_field(get_field(msg, "header"), "stamp")
        return True
    except (AttributeError, KeyError, TypeError):
        return False


def header_stamp_ns(msg: Any) -> int:
    """header.stamp as int ns (ROS 1 and ROS 2 spellings of nanoseconds)."""
    stamp = get_field(get_field(msg, "header"), "stamp")
    for ns_name in ("nanosec", "nsec"):
        try:
            return int(get_field(stamp, "sec")) * 1_000_000_000 + int(get_field(stamp, ns_name))
        except (AttributeError, KeyError):
            continue
    raise AttributeError("header.stamp has neither nanosec nor nsec")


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


def _numbers(value: Any, where: str) -> np.ndarray:
    """A field value as a flat float64 vector (geometry types in their usual order)."""
    if isinstance(value, (int, float, np.number, bool)):
        return np.array([float(value)])
    if isinstance(value, (np.ndarray, list, tuple, bytes)):
        arr = np.asarray(list(value) if isinstance(value, bytes) else value)
        if arr.dtype.kind in "biuf":
            return arr.astype(np.float64).ravel()
        return np.concatenate([_numbers(v, where) for v in value]) if len(arr) else np.zeros(0)
    for group in (("position", "orientation"), ("linear", "angular"), ("translation", "rotation"),
                  ("force", "torque"), ("x", "y", "z", "w"), ("x", "y", "z")):
        try:
            parts = [get_field(value, g) for g in group]
        except (AttributeError, KeyError, TypeError):
            continue
        return np.concatenate([_numbers(p, where) for p in parts])
    raise ValueError(f"field {where} holds {type(value).__name__}, not numbers")


def resolve_field(msg: Any, path: str) -> Any:
    value = msg
    for name in [p for p in path.split(".") if p]:
        value = get_field(value, name)
    return value


def vector_from(msg: Any, msgtype: str, field: str | None, names: list[str] | None = None,
                index: list[int] | int | None = None) -> np.ndarray:
    """Numbers at `field` (JointState entries picked by `names`, then by `index`).

    A path that is not found at the top is tried under the type's usual root, so
    `position` works on PoseStamped (pose.position) and `linear` on TwistStamped.
    Raises KeyError/AttributeError/ValueError; callers add topic and time.
    """
    t = canonical_type(msgtype)
    if t == ODOMETRY and field in (None, "planar"):
        vec = planar_odometry(msg)
        return vec[[index] if isinstance(index, int) else list(index)] if index is not None else vec
    field = DEFAULT_FIELD.get(t, "") if field is None else field
    try:
        value = resolve_field(msg, field)
    except (AttributeError, KeyError):
        root = DEFAULT_FIELD.get(t)
        if not root:
            raise
        value = resolve_field(msg, f"{root}.{field}")
    vec = _numbers(value, field)
    if names:
        have = list(get_field(msg, "name"))
        missing = [n for n in names if n not in have]
        if missing:
            raise KeyError(f"joint names {missing} not in message (has {have})")
        vec = vec[[have.index(n) for n in names]]
    if index is not None:
        vec = vec[[index] if isinstance(index, int) else list(index)]
    return vec


def planar_odometry(msg: Any) -> np.ndarray:
    """[x, y, yaw, vx, vy, wz] of a nav_msgs/Odometry (names: PLANAR_NAMES)."""
    pose, twist = resolve_field(msg, "pose.pose"), resolve_field(msg, "twist.twist")
    p, q = get_field(pose, "position"), get_field(pose, "orientation")
    qx, qy, qz, qw = (float(get_field(q, k)) for k in ("x", "y", "z", "w"))
    yaw = np.arctan2(2 * (qw * qz + qx * qy), 1 - 2 * (qy * qy + qz * qz))
    lin, ang = get_field(twist, "linear"), get_field(twist, "angular")
    return np.array([float(get_field(p, "x")), float(get_field(p, "y")), yaw, float(get_field(lin, "x")),
                     float(get_field(lin, "y")), float(get_field(ang, "z"))])


def vector_names(msgtype: str, field: str | None, index: list[int] | int | None = None) -> list[str] | None:
    """Names a type's reading gives its entries where the type says them (Odometry's planar
    reading); None elsewhere (JointState names come from the message)."""
    if canonical_type(msgtype) == ODOMETRY and field in (None, "planar"):
        return (PLANAR_NAMES if index is None
                else [PLANAR_NAMES[i] for i in ([index] if isinstance(index, int) else index)])
    return None


def text_from(msg: Any) -> str:
    return str(get_field(msg, "data"))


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
