"""Minimal PNG reading and writing with numpy + zlib (no PIL in Debian's python3 here, nor in Blender's).

read_png(path) -> uint8 array (H, W, C), C = 1 grey, 2 grey+alpha, 3 RGB, 4 RGBA; 8-bit, non-interlaced
(what Blender, perm and scikit-image write). write_png(path, array) writes 8-bit grey / RGB / RGBA.
Errors are ValueError naming the file and what was expected.
"""
import struct
import zlib

import numpy as np

_SIG = b"\x89PNG\r\n\x1a\n"
_CHANNELS = {0: 1, 4: 2, 2: 3, 6: 4}


def _unfilter(raw, h, w, c, path):
    stride = w * c
    out = np.zeros((h, stride), np.uint8)
    prev = np.zeros(stride, np.int32)
    pos = 0
    for y in range(h):
        if pos + 1 + stride > len(raw):
            raise ValueError(f"{path}: image data truncated at row {y}")
        ftype = raw[pos]
        line = np.frombuffer(raw, np.uint8, stride, pos + 1).astype(np.int32)
        pos += 1 + stride
        if ftype == 0:
            cur = line
        elif ftype == 1:  # Sub: running sum per channel
            cur = line.copy()
            for x in range(c, stride):
                cur[x] = (cur[x] + cur[x - c]) & 255
        elif ftype == 2:  # Up
            cur = (line + prev) & 255
        elif ftype == 3:  # Average
            cur = line.copy()
            for x in range(stride):
                left = cur[x - c] if x >= c else 0
                cur[x] = (cur[x] + ((left + prev[x]) >> 1)) & 255
        elif ftype == 4:  # Paeth
            cur = line.copy()
            for x in range(stride):
                a = cur[x - c] if x >= c else 0
                b = prev[x]
                cc = prev[x - c] if x >= c else 0
                p = a + b - cc
                pa, pb, pc = abs(p - a), abs(p - b), abs(p - cc)
                pred = a if (pa <= pb and pa <= pc) else (b if pb <= pc else cc)
                cur[x] = (cur[x] + pred) & 255
        else:
            raise ValueError(f"{path}: row {y}: unknown PNG filter type {ftype}")
        out[y] = cur
        prev = cur
    return out.reshape(h, w, c)


def read_png(path):
    data = open(path, "rb").read()
    if not data.startswith(_SIG):
        raise ValueError(f"{path}: not a PNG file (bad signature)")
    pos, idat, hdr = 8, [], None
    while pos + 8 <= len(data):
        (n,) = struct.unpack(">I", data[pos:pos + 4])
        kind = data[pos + 4:pos + 8]
        body = data[pos + 8:pos + 8 + n]
        pos += 12 + n
        if kind == b"IHDR":
            hdr = struct.unpack(">IIBBBBB", body)
        elif kind == b"IDAT":
            idat.append(body)
        elif kind == b"IEND":
            break
    if hdr is None:
        raise ValueError(f"{path}: no IHDR chunk")
    w, h, depth, ctype, _, _, interlace = hdr
    if depth != 8 or ctype not in _CHANNELS or interlace:
        raise ValueError(f"{path}: expected an 8-bit non-interlaced grey/RGB(A) PNG, got depth {depth}, "
                         f"colour type {ctype}, interlace {interlace}")
    return _unfilter(zlib.decompress(b"".join(idat)), h, w, _CHANNELS[ctype], path)


def write_png(path, array):
    a = np.asarray(array)
    if a.dtype != np.uint8:
        raise ValueError(f"{path}: write_png expects uint8, got {a.dtype}")
    if a.ndim == 2:
        a = a[:, :, None]
    if a.ndim != 3 or a.shape[2] not in (1, 3, 4):
        raise ValueError(f"{path}: write_png expects (H, W), (H, W, 3) or (H, W, 4), got {a.shape}")
    h, w, c = a.shape
    ctype = {1: 0, 3: 2, 4: 6}[c]
    raw = b"".join(b"\x00" + a[y].tobytes() for y in range(h))

    def chunk(kind, body):
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body) & 0xFFFFFFFF)

    with open(path, "wb") as f:
        f.write(_SIG + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, ctype, 0, 0, 0))
                + chunk(b"IDAT", zlib.compress(raw, 9)) + chunk(b"IEND", b""))
