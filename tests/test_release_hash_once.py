"""The release's own verify shares the build's work: shard files are not hashed a second time.

The builder hashes each shard file as it commits it (the manifest entry's sha256) and hands
those digests to its verify; every other file is hashed there, and the deep checks still read
every shard. A later `verify` hashes everything itself and reuses the build's verification.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from _release_helpers import write_sim_input

from dlo_data.release import verify as V
from dlo_data.release.build import ReleaseOptions, build_release


@pytest.fixture
def hashed(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    seen: list[str] = []
    real = V._hash

    def spy(root: Path, rel: str) -> str:
        seen.append(rel)
        return real(root, rel)

    monkeypatch.setattr(V, "_hash", spy)
    return seen


def test_the_builds_verify_hashes_only_what_the_build_did_not(tmp_path: Path,
                                                              hashed: list[str]) -> None:
    sim = write_sim_input(tmp_path / "sim", 12, 3)
    out = tmp_path / "rel"
    m = build_release([sim], out, ReleaseOptions(figures=False, jobs=1))
    shard_files = {f.path for s in m.shards for f in (s.parquet, s.mcap) if f is not None}
    assert shard_files and any(p.endswith(".mcap") for p in shard_files)
    assert not shard_files & set(hashed)  # the build's digests were used
    assert "README.md" in hashed and "manifest.json" in hashed  # the rest was hashed
    hashed.clear()
    report = V.verify_release(out)  # a later verify: every file hashed, the checks reused
    assert report.ok, report.errors
    assert shard_files <= set(hashed)
    assert "reused" in report.checked


def test_a_known_digest_of_another_size_is_not_taken(tmp_path: Path, hashed: list[str]) -> None:
    (tmp_path / "a.bin").write_bytes(b"x" * 10)
    (tmp_path / "b.bin").write_bytes(b"y" * 10)
    got = V.folder_digests(tmp_path, known={"a.bin": (10, "f" * 64), "b.bin": (11, "0" * 64)})
    assert got["a.bin"] == "f" * 64  # taken as the writer's digest
    assert hashed == ["b.bin"] and got["b.bin"] != "0" * 64  # another size: hashed
