"""Damaged files for the bad-input tests: an .npz archive whose member fails its CRC check."""

import struct
import zipfile
from pathlib import Path


def flip_member_byte(path: Path, member: str) -> None:
    """Flips the last data byte of one .npz member: the archive still opens, the member's CRC
    fails when it is read."""
    with zipfile.ZipFile(path) as z:
        info = z.getinfo(member)
    raw = bytearray(path.read_bytes())
    start = info.header_offset
    name_len, extra_len = struct.unpack("<HH", raw[start + 26 : start + 30])
    raw[start + 30 + name_len + extra_len + info.compress_size - 1] ^= 0xFF
    path.write_bytes(bytes(raw))
