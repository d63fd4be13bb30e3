"""Write RGB images as PNG with the standard library only (zlib).

    python -c "import png, numpy as np; png.write('x.png', np.zeros((8, 8, 3), np.uint8))"
"""
import struct
import zlib

import numpy as np


def encode(rgb: np.ndarray) -> bytes:
    """PNG bytes of an (H, W, 3) uint8 array."""
    rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
    h, w, _ = rgb.shape
    raw = b"".join(b"\x00" + rgb[y].tobytes() for y in range(h))

    def chunk(tag, data):
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data))
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b""))


def write(path: str, rgb: np.ndarray) -> None:
    with open(path, "wb") as f:
        f.write(encode(rgb))
