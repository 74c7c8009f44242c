"""A tiny raster canvas (numpy) with a 5x7 bitmap font, written as PNG with zlib.

Enough for the benchmark's bar charts without a plotting dependency: filled rectangles, lines
and upper-case text. PNG: 8-bit RGB, one IDAT chunk, filter 0 on every row.
"""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import numpy as np

# 5x7 glyphs, rows top to bottom ('1' = ink). Lower case is drawn as upper case.
_GLYPHS = {
    "0": "01110 10001 10011 10101 11001 10001 01110", "1": "00100 01100 00100 00100 00100 00100 01110",
    "2": "01110 10001 00001 00010 00100 01000 11111", "3": "11111 00010 00100 00010 00001 10001 01110",
    "4": "00010 00110 01010 10010 11111 00010 00010", "5": "11111 10000 11110 00001 00001 10001 01110",
    "6": "00110 01000 10000 11110 10001 10001 01110", "7": "11111 00001 00010 00100 01000 01000 01000",
    "8": "01110 10001 10001 01110 10001 10001 01110", "9": "01110 10001 10001 01111 00001 00010 01100",
    "A": "01110 10001 10001 11111 10001 10001 10001", "B": "11110 10001 10001 11110 10001 10001 11110",
    "C": "01110 10001 10000 10000 10000 10001 01110", "D": "11100 10010 10001 10001 10001 10010 11100",
    "E": "11111 10000 10000 11110 10000 10000 11111", "F": "11111 10000 10000 11110 10000 10000 10000",
    "G": "01110 10001 10000 10111 10001 10001 01111", "H": "10001 10001 10001 11111 10001 10001 10001",
    "I": "01110 00100 00100 00100 00100 00100 01110", "J": "00111 00010 00010 00010 00010 10010 01100",
    "K": "10001 10010 10100 11000 10100 10010 10001", "L": "10000 10000 10000 10000 10000 10000 11111",
    "M": "10001 11011 10101 10101 10001 10001 10001", "N": "10001 10001 11001 10101 10011 10001 10001",
    "O": "01110 10001 10001 10001 10001 10001 01110", "P": "11110 10001 10001 11110 10000 10000 10000",
    "Q": "01110 10001 10001 10001 10101 10010 01101", "R": "11110 10001 10001 11110 10100 10010 10001",
    "S": "01111 10000 10000 01110 00001 00001 11110", "T": "11111 00100 00100 00100 00100 00100 00100",
    "U": "10001 10001 10001 10001 10001 10001 01110", "V": "10001 10001 10001 10001 10001 01010 00100",
    "W": "10001 10001 10001 10101 10101 10101 01010", "X": "10001 10001 01010 00100 01010 10001 10001",
    "Y": "10001 10001 01010 00100 00100 00100 00100", "Z": "11111 00001 00010 00100 01000 10000 11111",
    ".": "00000 00000 00000 00000 00000 01100 01100", "-": "00000 00000 00000 11111 00000 00000 00000",
    "_": "00000 00000 00000 00000 00000 00000 11111", "%": "11000 11001 00010 00100 01000 10011 00011",
    "(": "00010 00100 01000 01000 01000 00100 00010", ")": "01000 00100 00010 00010 00010 00100 01000",
    "/": "00000 00001 00010 00100 01000 10000 00000", ":": "00000 01100 01100 00000 01100 01100 00000",
    "*": "00000 00100 10101 01110 10101 00100 00000", "+": "00000 00100 00100 11111 00100 00100 00000",
    ",": "00000 00000 00000 00000 01100 00100 01000", "=": "00000 00000 11111 00000 11111 00000 00000",
    " ": "00000 00000 00000 00000 00000 00000 00000",
}
_FONT = {c: np.array([[ch == "1" for ch in row] for row in g.split()], dtype=bool)
         for c, g in _GLYPHS.items()}
_UNKNOWN = np.ones((7, 5), dtype=bool)


class Canvas:
    def __init__(self, width: int, height: int, background=(255, 255, 255)):
        self.img = np.empty((height, width, 3), dtype=np.uint8)
        self.img[:] = background
        self.height, self.width = height, width

    def rect(self, x0: float, y0: float, x1: float, y1: float, color) -> None:
        """Filled rectangle with corners (x0, y0), (x1, y1) in pixels (clipped)."""
        xa, xb = sorted((int(round(x0)), int(round(x1))))
        ya, yb = sorted((int(round(y0)), int(round(y1))))
        xa, ya = max(xa, 0), max(ya, 0)
        xb, yb = min(xb, self.width), min(yb, self.height)
        if xb > xa and yb > ya:
            self.img[ya:yb, xa:xb] = color

    def hline(self, x0: float, x1: float, y: float, color, width: int = 1) -> None:
        self.rect(x0, y, x1, y + width, color)

    def vline(self, x: float, y0: float, y1: float, color, width: int = 1) -> None:
        self.rect(x, y0, x + width, y1, color)

    def frame(self, x0, y0, x1, y1, color) -> None:
        self.hline(x0, x1, y0, color)
        self.hline(x0, x1 + 1, y1, color)
        self.vline(x0, y0, y1, color)
        self.vline(x1, y0, y1, color)

    @staticmethod
    def text_width(text: str, scale: int = 2) -> int:
        return max(0, len(text) * 6 * scale - scale)

    def text(self, x: float, y: float, text: str, color=(0, 0, 0), scale: int = 2,
             anchor: str = "left") -> None:
        """Text with its top at y; anchor left / center / right at x."""
        w = self.text_width(text, scale)
        x = x - (w / 2 if anchor == "center" else w if anchor == "right" else 0)
        x, y = int(round(x)), int(round(y))
        for i, ch in enumerate(text):
            glyph = _FONT.get(ch.upper(), _UNKNOWN)
            big = np.kron(glyph, np.ones((scale, scale), dtype=bool))
            gx = x + i * 6 * scale
            ys, xs = np.nonzero(big)
            ys, xs = ys + y, xs + gx
            keep = (ys >= 0) & (ys < self.height) & (xs >= 0) & (xs < self.width)
            self.img[ys[keep], xs[keep]] = color

    def png_bytes(self) -> bytes:
        return encode_png(self.img)

    def save(self, path: str | Path) -> None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(self.png_bytes())


def encode_png(rgb: np.ndarray) -> bytes:
    """PNG bytes of an (H, W, 3) uint8 image."""
    rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
    h, w, _ = rgb.shape
    raw = np.concatenate([np.zeros((h, 1), dtype=np.uint8), rgb.reshape(h, w * 3)], axis=1)

    def chunk(kind: bytes, data: bytes) -> bytes:
        return (struct.pack(">I", len(data)) + kind + data
                + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF))

    header = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)  # 8-bit RGB, no interlace
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header)
            + chunk(b"IDAT", zlib.compress(raw.tobytes(), 9)) + chunk(b"IEND", b""))


def decode_png(data: bytes) -> np.ndarray:
    """Read back what ``encode_png`` writes (8-bit RGB, filter 0): for tests."""
    assert data[:8] == b"\x89PNG\r\n\x1a\n", "not a PNG"
    pos, idat, w, h = 8, b"", 0, 0
    while pos < len(data):
        (length,) = struct.unpack(">I", data[pos:pos + 4])
        kind = data[pos + 4:pos + 8]
        body = data[pos + 8:pos + 8 + length]
        (crc,) = struct.unpack(">I", data[pos + 8 + length:pos + 12 + length])
        assert crc == zlib.crc32(kind + body) & 0xFFFFFFFF, f"bad CRC in {kind!r}"
        if kind == b"IHDR":
            w, h, depth, ctype = struct.unpack(">IIBB", body[:10])
            assert (depth, ctype) == (8, 2)
        elif kind == b"IDAT":
            idat += body
        pos += 12 + length
    raw = np.frombuffer(zlib.decompress(idat), dtype=np.uint8).reshape(h, 1 + 3 * w)
    assert np.all(raw[:, 0] == 0), "only filter 0 is supported"
    return raw[:, 1:].reshape(h, w, 3)
