"""Hostile recordings (sizes declared far beyond what they hold) are bad recordings, not crashes.

Each file is a few KB on disk and declares gigabytes or terabytes; loading first and checking
later raised MemoryError and aborted the whole run. Every case here must be refused from its
header, named with the reason, while the good recordings of the same run are ingested.
"""

from __future__ import annotations

import io
import struct
import zipfile
import zlib
from pathlib import Path

import numpy as np
import pytest
from _ingest_helpers import rope_state, write_chain

from dlo_data.ingest import IngestError, ingest
from dlo_data.ingest.images import decode_color
from dlo_data.validate import validate_dataset

HUGE_SHAPE = (10**6, 10**6)  # 8 TB of float64


def _npy_header_only(shape: tuple[int, ...], payload: bytes = b"\0" * 64) -> bytes:
    """An .npy whose header declares `shape` float64 but which holds only `payload`."""
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        buf, {"descr": "<f8", "fortran_order": False, "shape": shape})
    return buf.getvalue() + payload


def _tuple_members(rng: np.random.Generator) -> dict[str, bytes]:
    s = rope_state(rng)
    arrays = {"s_obs": s, "s_next": s, "tgtA": np.r_[s[5, :2] + 0.01, 0.05],
              "tgtB": np.full(3, np.nan), "linkA": np.int64(5), "linkB": np.int64(-1)}
    out = {}
    for k, v in arrays.items():
        b = io.BytesIO()
        np.save(b, np.asarray(v))
        out[k] = b.getvalue()
    return out


def _write_npz(path: Path, members: dict[str, bytes]) -> None:
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z:
        for k, v in members.items():
            z.writestr(f"{k}.npy", v)


def _declare_size(path: Path, member: str, size: int) -> None:
    """Patch a zip so `member` declares `size` uncompressed bytes (local and central headers)."""
    data = bytearray(path.read_bytes())
    name = member.encode()
    for sig, name_at, size_at in ((b"PK\x03\x04", 30, 22), (b"PK\x01\x02", 46, 24)):
        at = data.find(sig)
        while at >= 0:
            n = struct.unpack_from("<H", data, at + name_at - (4 if sig == b"PK\x03\x04" else 18))
            if data[at + name_at: at + name_at + n[0]] == name:
                struct.pack_into("<I", data, at + size_at, size)
            at = data.find(sig, at + 4)
    path.write_bytes(bytes(data))


@pytest.fixture()
def rig(tmp_path: Path) -> Path:
    rng = np.random.default_rng(31)
    src = tmp_path / "rig"
    write_chain(src / "collect_good", rng, 3)
    (src / "collect_bad").mkdir()
    return src


def test_npz_declaring_a_huge_array_is_dropped_not_loaded(rig, tmp_path):
    members = _tuple_members(np.random.default_rng(1))
    members["s_obs"] = _npy_header_only(HUGE_SHAPE)
    _write_npz(rig / "collect_bad" / "tuple_000.npz", members)
    assert (rig / "collect_bad" / "tuple_000.npz").stat().st_size < 4096
    s = ingest(rig, tmp_path / "ds", fmt="tuples")
    assert s.rejected == {"too_large": 1}
    msg = str(s.rejections[0])
    assert "tuple_000.npz" in msg and "(1000000, 1000000)" in msg and "s_obs" in msg
    assert (s.episodes, s.transitions) == (1, 3) and validate_dataset(tmp_path / "ds").ok


def test_zip_member_declaring_gigabytes_is_refused_before_decompressing(rig, tmp_path):
    path = rig / "collect_bad" / "tuple_000.npz"
    _write_npz(path, _tuple_members(np.random.default_rng(2)))
    _declare_size(path, "s_next.npy", 0xF000_0000)  # 3.75 GiB, the file is ~3 KB
    assert zipfile.ZipFile(path).getinfo("s_next.npy").file_size == 0xF000_0000
    s = ingest(rig, tmp_path / "ds", fmt="tuples")
    assert s.rejected == {"too_large": 1}
    assert "s_next" in s.rejections[0].message and "uncompressed" in s.rejections[0].message
    assert s.episodes == 1


def test_members_the_layout_does_not_read_are_never_decompressed(rig, tmp_path):
    path = rig / "collect_bad" / "tuple_000.npz"
    members = _tuple_members(np.random.default_rng(3))
    members["camera_frames"] = _npy_header_only(HUGE_SHAPE)
    _write_npz(path, members)
    _declare_size(path, "camera_frames.npy", 0xF000_0000)
    s = ingest(rig, tmp_path / "ds", fmt="tuples")
    assert not s.rejected and (s.episodes, s.transitions) == (2, 4)


def test_wrong_keys_say_missing_keys(rig, tmp_path):
    members = _tuple_members(np.random.default_rng(4))
    members["state"] = members.pop("s_obs")
    _write_npz(rig / "collect_bad" / "tuple_000.npz", members)
    s = ingest(rig, tmp_path / "ds", fmt="tuples")
    assert s.rejected == {"missing_keys": 1}
    assert "missing keys s_obs (the file has " in s.rejections[0].message


def _aloha_states(path: Path, n: int, *, state_shape: tuple[int, ...] | None = None,
                  images: tuple[int, ...] | None = None) -> None:
    import h5py

    rng = np.random.default_rng(5)
    s = rope_state(rng)
    with h5py.File(path, "w") as f:
        if state_shape is None:
            f.create_dataset("rope_state", data=np.stack([s + [0.001 * k, 0, 0]
                                                          for k in range(n)]))
        else:  # declared, never written: the file stays a few KB
            f.create_dataset("rope_state", shape=state_shape, dtype="f8",
                             chunks=(1, 1000, 1000))
        if images is not None:
            f.create_dataset("observations/images/cam_high", shape=images, dtype="u1",
                             chunks=(1, 100, 100, 3))
        g = f.create_group("rope_action")
        g.create_dataset("active", data=np.array([[True, False]] * (n - 1)))
        g.create_dataset("index", data=np.array([[5, 0]] * (n - 1)))
        g.create_dataset("delta", data=np.array([[[0.001, 0.0], [0.0, 0.0]]] * (n - 1)))


@pytest.mark.parametrize(("case", "words"), [
    ("state", "/rope_state declares shape (3, 1000000, 1000000)"),
    ("image", "cam_high declares shape (3, 100000, 100000, 3)"),
    ("actions", "/rope_action/active declares shape (1000000000, 2)"),
])
def test_hdf5_dataset_declared_huge_is_a_skipped_recording(tmp_path, case, words):
    pytest.importorskip("h5py")
    import h5py

    src = tmp_path / "aloha"
    src.mkdir()
    _aloha_states(src / "episode_0.hdf5", 3)
    bad = src / "episode_1.hdf5"
    if case == "state":
        _aloha_states(bad, 3, state_shape=(3, 10**6, 10**6))
    elif case == "image":
        _aloha_states(bad, 3, images=(3, 100_000, 100_000, 3))
        with h5py.File(bad, "a") as f:
            del f["rope_state"]
            f["observations/depth/cam_high"] = np.zeros((3, 4, 4), np.uint16)
    else:
        _aloha_states(bad, 3)
        with h5py.File(bad, "a") as f:
            del f["rope_action/active"]
            f.create_dataset("rope_action/active", shape=(10**9, 2), dtype="?",
                             chunks=(1000, 2))
    assert bad.stat().st_size < 64 * 1024
    s = ingest(src, tmp_path / "ds", fmt="aloha-hdf5")
    assert s.episodes == 1 and len(s.skipped) == 1
    rec, msg = s.skipped[0]
    assert rec == "episode_1.hdf5" and words in msg and "refused before reading" in msg
    with pytest.raises(IngestError, match="refused before reading"):
        ingest(src, tmp_path / "ds2", fmt="aloha-hdf5", strict=True)


def _png_header_huge(w: int = 12000, h: int = 12000) -> bytes:
    """A valid 8-bit grey PNG of w x h zeros: 140 KB on disk, 144 Mpx decoded."""
    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(
            ">I", zlib.crc32(kind + body) & 0xFFFFFFFF)
    c = zlib.compressobj(1)
    rows = b"\0" * ((w + 1) * 100)
    idat = b"".join(c.compress(rows) for _ in range(h // 100)) + c.flush()
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 0, 0, 0, 0))
            + chunk(b"IDAT", idat) + chunk(b"IEND", b""))


def test_huge_png_is_refused_before_decoding(tmp_path, monkeypatch):
    from PIL import ImageFile

    png = _png_header_huge()
    decoded = []
    real_load = ImageFile.ImageFile.load
    monkeypatch.setattr(ImageFile.ImageFile, "load",
                        lambda self: decoded.append(self.size) or real_load(self))
    try:  # PNGs are decoded by OpenCV where it is installed, else by Pillow
        import cv2
    except ImportError:
        cv2 = None
    else:
        real_imdecode = cv2.imdecode
        monkeypatch.setattr(cv2, "imdecode", lambda buf, flags: decoded.append(
            "cv2") or real_imdecode(buf, flags))
    try:  # and 8-bit RGB PNGs by libspng before OpenCV, where pyspng is installed
        import pyspng
    except ImportError:
        pyspng = None
    else:
        real_spng = pyspng.load
        monkeypatch.setattr(pyspng, "load", lambda data, *a, **k: decoded.append(
            "spng") or real_spng(data, *a, **k))
    from dlo_data.ingest import png_rows

    try:  # and before either, by libdeflate + NumPy unfiltering where `deflate` is installed
        import deflate  # noqa: F401
    except ImportError:
        rows = False
    else:
        rows = True
        real_rows = png_rows.decode
        monkeypatch.setattr(png_rows, "decode", lambda data, library: decoded.append(
            "rows") or real_rows(data, library))
    with pytest.raises(IngestError, match=r"x\.png, frame 0: image declares 12000 x 12000"):
        decode_color(png, file="x.png", frame=0)
    assert decoded == []  # not a pixel decoded
    small = io.BytesIO()
    from PIL import Image

    Image.new("RGB", (8, 4)).save(small, format="PNG")
    assert decode_color(small.getvalue(), file="y.png").shape == (4, 8, 3)
    assert decoded == (["rows"] if rows and cv2 is not None else ["spng"] if pyspng is not None
                       else ["cv2"] if cv2 is not None else [(8, 4)])


def test_rgbd_recording_with_a_huge_png_is_skipped_and_named(tmp_path):
    from dlo_data.ingest import perceive_frames as pf

    ep = tmp_path / "src" / "episode_000"
    (ep / "color").mkdir(parents=True)
    (ep / "depth").mkdir()
    pf.preset_camera("d435").to_json(ep / "camera.json")
    (ep / "color" / "000000.png").write_bytes(_png_header_huge())
    (ep / "color" / "000001.png").write_bytes(_png_header_huge())
    (ep / "actions.jsonl").write_text('{"left_active": true, "left_index": 3, "left_delta": '
                                      '[0.01, 0], "right_active": false}\n')
    s = ingest(tmp_path / "src", tmp_path / "ds", fmt="rgbd")
    assert s.episodes == 0 and len(s.skipped) == 1
    assert "000000.png" in s.skipped[0][1] and "12000 x 12000" in s.skipped[0][1]
    assert not (tmp_path / "ds").exists()
