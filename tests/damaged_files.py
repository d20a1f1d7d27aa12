"""Damaged files for the bad-input tests: an .npz archive whose member fails its CRC check, an
HDF5 file with an unreadable dataset."""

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


def corrupt_hdf5_dataset(path: Path, key: str) -> None:
    """Rewrites dataset `key` of an HDF5 file as one gzip chunk and garbles that chunk's bytes:
    the file and its keys open, reading the dataset fails in h5py's filter (OSError)."""
    import h5py

    with h5py.File(path, "a") as f:
        data = f[key][()]
        del f[key]
        f.create_dataset(key, data=data, chunks=data.shape, compression="gzip")
    with h5py.File(path, "r") as f:
        info = f[key].id.get_chunk_info(0)
    raw = bytearray(path.read_bytes())
    for i in range(info.byte_offset + 4, info.byte_offset + min(info.size, 40)):
        raw[i] ^= 0xFF
    path.write_bytes(bytes(raw))
