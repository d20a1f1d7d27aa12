"""Optional pre-decoded frame cache: one uint8 [T, H, W, 3] .npy per data file and resolution.

Layout: `<data_dir>/.recon_cache/<W>x<H>/<relative path, '/' -> '__'>.<path hash>.npy`, with a
`.src.json` beside it recording the source file's size and mtime when it was decoded. The
pipeline memory-maps these (no JPEG decode, no h5py in the hot path) when one exists for the
model resolution, has the file's T steps and its source is unchanged (same size and mtime: a
copy with an older mtime, `cp -p` or `rsync -a`, is not mistaken for the cached one); otherwise
it decodes the JPEGs. The hash of the relative path keeps `a/b__c.h5` and `a__b/c.h5` apart.
The dot folder keeps the cache out of `list_files`. Files are written to a temporary name and
renamed, so an interrupted `recon data cache` never leaves a truncated cache that looks valid.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import zipfile
from pathlib import Path

import numpy as np

from recon_jax.data import recon_h5

log = logging.getLogger("recon_jax.data")
CACHE_DIRNAME = ".recon_cache"


def cache_path(data_dir: str | Path, file: str | Path, image_hw: tuple[int, int]) -> Path:
    """Where the cache of `file` (inside data_dir) at image_hw=(H, W) lives.

    Named by the file's path relative to data_dir as listed, symlinks not followed: a folder
    of links to other collections (e.g. one folder per light, the same file names in each:
    TrainConfig.twin_share) gives each link its own cache. Resolving them named two twins'
    caches by their common file name, so one light's frames were read for both."""
    data_dir, file = Path(os.path.abspath(data_dir)), Path(os.path.abspath(file))
    try:
        rel = file.relative_to(data_dir)
    except ValueError:  # a file outside data_dir: its whole path names it
        rel = Path("/", *file.parts[1:])  # absolute: another name space than the relative paths
    h, w = image_hw
    tag = hashlib.sha256(rel.as_posix().encode()).hexdigest()[:12]
    readable = "__".join(p for p in rel.parts[-8:] if p != "/")  # the hash keeps names unique
    return data_dir / CACHE_DIRNAME / f"{w}x{h}" / f"{readable}.{tag}.npy"


def _source_stamp(file) -> dict:
    st = Path(file).stat()
    return {"size": int(st.st_size), "mtime_ns": int(st.st_mtime_ns)}


def _stamp_path(cache_file: Path) -> Path:
    return cache_file.with_name(cache_file.name[: -len(".npy")] + ".src.json")


def open_cache(
    data_dir: str | Path, file: str | Path, num_steps: int, image_hw: tuple[int, int]
) -> np.ndarray | None:
    """Read-only memmap [T, H, W, 3] of the file's cache, or None if absent, stale or mismatched."""
    path = cache_path(data_dir, file, image_hw)
    if not path.exists():
        return None
    try:
        arr = np.load(path, mmap_mode="r", allow_pickle=False)
    except (OSError, ValueError, EOFError, OverflowError, zipfile.BadZipFile) as e:
        # empty (EOFError), truncated or garbled header, pickled objects, a broken zip: the
        # cache is only a copy, so it is decoded again
        log.warning("%s: ignoring unreadable cache (%s: %s)", path, type(e).__name__, e)
        return None
    if not isinstance(arr, np.ndarray):  # an .npz archive under the cache's name
        arr.close()
        log.warning("%s: ignoring unreadable cache (an .npz archive, not one array)", path)
        return None
    want = (num_steps, *image_hw, 3)
    if arr.dtype != np.uint8 or arr.shape != want:
        log.warning("%s: ignoring cache of shape %s, expected %s", path, arr.shape, want)
        return None
    try:
        stamp = json.loads(_stamp_path(path).read_text())
    except (OSError, json.JSONDecodeError):
        stamp = None
    if stamp != _source_stamp(file):
        log.warning("%s: ignoring cache of another version of %s (size or mtime)", path, file)
        return None
    return arr


def write_file_cache(
    data_dir: str | Path,
    file: str | Path,
    image_hw: tuple[int, int],
    segments: tuple[tuple[int, int], ...] | None = None,
) -> Path:
    """Decodes every frame of one file into its cache; raises recon_h5.BadFileError.

    A frame outside `segments` (collision steps, never read) that fails to decode is stored as
    zeros instead of failing the file, matching what index_file checks.
    """
    import h5py

    out = cache_path(data_dir, file, image_hw)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + f".tmp{os.getpid()}")
    stamp = _source_stamp(file)  # before reading: a file changed meanwhile reads as stale
    try:
        with h5py.File(file, "r", locking=False) as f:
            images = f[recon_h5.IMAGE_KEY]
            arr = np.lib.format.open_memmap(
                tmp, mode="w+", dtype=np.uint8, shape=(len(images), *image_hw, 3)
            )
            for t in range(len(images)):
                try:
                    try:
                        raw = images[t]
                    except Exception as e:  # h5py: OSError etc. on a corrupt chunk
                        raise recon_h5.BadFileError(
                            f"cannot read {recon_h5.IMAGE_KEY} ({type(e).__name__}: {e})"
                        ) from None
                    arr[t] = recon_h5.decode_frame(raw, image_hw)
                except recon_h5.BadFileError as e:
                    if segments is None or any(a <= t < b for a, b in segments):
                        raise recon_h5.BadFileError(f"frame {t}: {e}") from None
                    arr[t] = 0
            arr.flush()
            del arr
        _stamp_path(out).unlink(missing_ok=True)  # no stamp while the frames are replaced
        os.replace(tmp, out)
        stamp_tmp = out.with_name(out.name + f".src.tmp{os.getpid()}")
        stamp_tmp.write_text(json.dumps(stamp))
        os.replace(stamp_tmp, _stamp_path(out))
    finally:
        tmp.unlink(missing_ok=True)
    return out


def _cache_one(data_dir, file, image_hw) -> str | None:
    """Caches one file unless a valid cache exists; returns the reason it was skipped, or None."""
    try:
        index = recon_h5.index_file(file, check_images=False)
        if open_cache(data_dir, file, index.num_steps, image_hw) is None:
            write_file_cache(data_dir, file, image_hw, index.segments)
    except recon_h5.BadFileError as e:
        return str(e)
    return None


def write_cache(
    data_dir: str | Path, image_hw: tuple[int, int], workers: int = 0, progress: bool = False
) -> tuple[int, list]:
    """Caches every good file under data_dir; returns (files written, [(file, reason)] skipped).

    workers > 1 decodes files in that many processes (spawned, so a parent that imported JAX is
    safe); decoding is per file and CPU-bound, so it scales with cores. The files written are
    the same either way. progress: a tqdm bar over files.
    """
    files = recon_h5.list_files(data_dir)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(files), desc="cache", unit="file")
    if workers > 1:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as pool:
            futures = [pool.submit(_cache_one, data_dir, f, image_hw) for f in files]
            reasons = []
            for fut in futures:
                reasons.append(fut.result())
                if bar is not None:
                    bar.update(1)
    else:
        reasons = []
        for f in files:
            reasons.append(_cache_one(data_dir, f, image_hw))
            if bar is not None:
                bar.update(1)
    if bar is not None:
        bar.close()
    skipped = []
    for file, reason in zip(files, reasons, strict=True):
        if reason is not None:
            log.warning("%s: skipped: %s", file, reason)
            skipped.append((str(file), reason))
    return len(files) - len(skipped), skipped
