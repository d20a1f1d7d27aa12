"""experiments/gpu_cache.sh: the compiled-kernel caches carried between GPU machines."""

import os
import pathlib
import subprocess

SCRIPT = pathlib.Path(__file__).resolve().parents[1] / "experiments" / "gpu_cache.sh"


def _run(*args, **env):
    full = {**os.environ, **{k: str(v) for k, v in env.items()}}
    return subprocess.run(["bash", str(SCRIPT), *args], env=full, capture_output=True, text=True)


def test_save_then_restore_round_trip(tmp_path):
    warp, xla, out = tmp_path / "warp", tmp_path / "xla", tmp_path / "out"
    (warp / "1.19.0").mkdir(parents=True)
    (warp / "1.19.0" / "kernel.cubin").write_bytes(b"\x7fELF" + bytes(range(256)))
    xla.mkdir()
    (xla / "entry").write_text("compiled")
    saved = _run("save", out, WARP_CACHE_PATH=warp, JAX_COMPILATION_CACHE_DIR=xla)
    assert saved.returncode == 0, saved.stderr
    assert sorted(p.name for p in out.iterdir()) == ["warp_cache.tar.gz", "xla_cache.tar.gz"]

    warp2, xla2 = tmp_path / "warp2", tmp_path / "xla2"
    restored = _run("restore", CACHE_DIR=out, WARP_CACHE_PATH=warp2, JAX_COMPILATION_CACHE_DIR=xla2)
    assert restored.returncode == 0, restored.stderr
    assert (warp2 / "1.19.0" / "kernel.cubin").read_bytes() == (
        warp / "1.19.0" / "kernel.cubin"
    ).read_bytes()
    assert (xla2 / "entry").read_text() == "compiled"


def test_oversized_empty_and_corrupt_caches(tmp_path):
    warp, xla, out = tmp_path / "warp", tmp_path / "xla", tmp_path / "out"
    warp.mkdir()
    (warp / "big").write_bytes(os.urandom(2 * 1048576))  # incompressible: packs to 2 MB
    xla.mkdir()  # empty: nothing to save
    saved = _run("save", out, WARP_CACHE_PATH=warp, JAX_COMPILATION_CACHE_DIR=xla, MAX_MB=1)
    assert saved.returncode == 0
    assert "over MAX_MB=1: not saved" in saved.stdout
    assert list(out.iterdir()) == []

    (out / "warp_cache.tar.gz").write_text("not an archive")
    restored = _run("restore", CACHE_DIR=out, WARP_CACHE_PATH=tmp_path / "w2")
    assert restored.returncode == 0  # a bad cache means a cold start, not a failed run
    assert "not a readable archive; starting cold" in restored.stdout

    assert _run("bogus").returncode == 2


def test_pack_archives_the_work_folder_under_its_name_then_saves_the_caches(tmp_path):
    import tarfile

    work, warp, out = tmp_path / "work", tmp_path / "warp", tmp_path / "out"
    (work / "chunks").mkdir(parents=True)
    (work / "chunks" / "c000.json").write_text('{"rows": []}')
    warp.mkdir()
    (warp / "kernel").write_text("sm_90")
    packed = _run("pack", work, "gpu_sec5", out, WARP_CACHE_PATH=warp,
                  JAX_COMPILATION_CACHE_DIR=tmp_path / "none")  # fmt: skip
    assert packed.returncode == 0, packed.stderr
    assert sorted(p.name for p in out.iterdir()) == ["gpu_sec5.tar.gz", "warp_cache.tar.gz"]
    with tarfile.open(out / "gpu_sec5.tar.gz") as tar:
        member = tar.extractfile("gpu_sec5/chunks/c000.json")
        assert member is not None and member.read() == b'{"rows": []}'
    assert "gpu_sec5.tar.gz" in packed.stdout  # what OUT holds is listed
    assert _run("pack", work).returncode != 0  # NAME and OUT_DIR are required
