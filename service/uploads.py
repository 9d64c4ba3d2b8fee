"""Uploaded frames: size, pixel and decompression-bomb limits checked before any pixel is decoded."""

from __future__ import annotations

import io
import warnings

import numpy as np
from PIL import Image, UnidentifiedImageError


class UploadError(ValueError):
    """An upload breaks a limit or cannot be decoded; `status` and `limit` shape the HTTP problem."""

    def __init__(self, message: str, *, status: int = 422, limit: str | None = None) -> None:
        super().__init__(message)
        self.status = status
        self.limit = limit


def decode_image(data: bytes, max_pixels: int, index: int = 0) -> np.ndarray:
    """PNG/JPEG/... bytes -> uint8 (H, W, 3). The header's size is checked before decoding, so a
    small file claiming a huge image (a decompression bomb) is refused without allocating it."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", Image.DecompressionBombWarning)
            image = Image.open(io.BytesIO(data))
            width, height = image.size
            if width * height > max_pixels:
                raise UploadError(
                    f"frames[{index}] is {width}x{height} = {width * height} pixels, more than "
                    f"max_image_pixels={max_pixels}",
                    status=413,
                    limit="max_image_pixels",
                )
            image.load()
    except UploadError:
        raise
    except (Image.DecompressionBombError, Image.DecompressionBombWarning) as exc:
        raise UploadError(
            f"frames[{index}] looks like a decompression bomb: {exc}", status=413, limit="max_image_pixels"
        ) from None
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as exc:
        raise UploadError(f"frames[{index}] is not a decodable image (PNG, JPEG, ...): {exc}") from None
    return np.asarray(image.convert("RGB"), dtype=np.uint8)
