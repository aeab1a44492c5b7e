"""Image headers are read by a real parser (PIL's) before any decode, with a pixel cap:
tricks that hid a bomb's size from a hand-written marker scan do not hide it now."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from reliability.common import jpeg_bomb
from wp_data.sources.payloads import ImagePayload
from wp_data.sources.image_decode import check_payload, decode_image, declared_size


def _jpeg(h: int = 24, w: int = 32) -> bytes:
    return cv2.imencode(".jpg", np.full((h, w, 3), 90, np.uint8))[1].tobytes()


def _stray_byte(jpeg: bytes) -> bytes:
    """One stray byte before the start-of-frame marker (libjpeg skips it, with a warning)."""
    i = next(i for i in range(2, len(jpeg) - 1) if jpeg[i] == 0xFF and jpeg[i + 1] in (0xC0, 0xC2))
    return jpeg[:i] + b"\x00" + jpeg[i:]


def _two_app1(jpeg: bytes) -> bytes:
    """Two 64 KB APP1 (EXIF-like) segments before everything else."""
    app1 = b"\xff\xe1" + (65535).to_bytes(2, "big") + b"x" * 65533
    return jpeg[:2] + app1 + app1 + jpeg[2:]


@pytest.mark.parametrize("trick", [lambda j: j, _stray_byte, _two_app1], ids=["plain", "stray_byte", "two_app1"])
def test_a_bomb_is_refused_before_decoding_however_its_header_is_dressed(trick):
    bomb = trick(jpeg_bomb(_jpeg()))
    assert declared_size(bomb, "jpeg") == (30000, 30000)
    with pytest.raises(ValueError, match="declares 30000x30000"):
        check_payload(ImagePayload(bomb, "jpeg"))
    with pytest.raises(ValueError, match="declares 30000x30000"):
        decode_image(ImagePayload(bomb, "jpeg"))


def test_a_good_jpeg_and_png_read_their_size_and_decode():
    jpeg = _two_app1(_jpeg(24, 32))
    assert declared_size(jpeg, "jpeg") == (24, 32)
    assert decode_image(ImagePayload(jpeg, "jpeg")).shape == (24, 32, 3)
    png = cv2.imencode(".png", np.zeros((5, 7, 3), np.uint8))[1].tobytes()
    assert declared_size(png, "png") == (5, 7)


def test_a_payload_with_no_readable_header_is_refused_not_decoded():
    with pytest.raises(ValueError, match="cannot read the jpeg header"):
        check_payload(ImagePayload(encoding="jpeg", data=b"\xff\xd8" + b"\x00" * 100))
