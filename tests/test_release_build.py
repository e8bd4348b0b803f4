"""A release from a sim and an ingested real dataset: load it, verify it, tamper with it.

The sim input is synthetic (schema-valid random episodes written through the store with the
`quick` recipe as its source): Newton generation on a CPU takes seconds per transition plus a
two-minute kernel compile, too slow for this suite. The real input goes through the actual
`dlo-data ingest --format tuples` path from rig tuple files.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from _ingest_helpers import rope_state, write_chain
from _release_helpers import write_sim_input
from typer.testing import CliRunner

from dlo_data.cli import app
from dlo_data.errors import DloDataError
from dlo_data.release.card import parse_card
from dlo_data.release.splits import SPLITS
from dlo_data.release.verify import verify_release
from dlo_data.schema import current_schema
from dlo_data.sim.recipe import load_recipe
from dlo_data.store.manifest import load_manifest
from dlo_data.store.reader import open_dataset
from dlo_data.store.writer import DatasetWriter
from dlo_data.synthetic import random_episode

runner = CliRunner()
N_SIM, T_SIM = 60, 4


def _cli(*args: str) -> object:
    result = runner.invoke(app, [str(a) for a in args])
    return result


def _make_inputs(base: Path) -> tuple[Path, Path]:
    sim = write_sim_input(base / "sim", N_SIM, T_SIM)
    raw = base / "raw"
    rng = np.random.default_rng(3)
    for k in range(8):  # 8 recordings (MPC runs) of two episodes each, two ropes
        folder = raw / f"collect_{k:02d}"
        rope = "blue" if k % 2 else "white"
        write_chain(folder, rng, 4, start=0, rope=rope)
        write_chain(folder, rng, 3, start=4, rope=rope, state=rope_state(rng))
    real = base / "real"
    r = _cli("ingest", raw, "--format", "tuples", "--out", real, "--no-progress")
    assert r.exit_code == 0, r.output
    return sim, real


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    base = tmp_path_factory.mktemp("release")
    sim, real = _make_inputs(base)
    rel = base / "REL"
    r = _cli("release", sim, real, "--out", rel, "--name", "rope-test", "--version", "0.1.0")
    assert r.exit_code == 0, r.output
    return {"base": base, "sim": sim, "real": real, "rel": rel}


def _card_meta(rel: Path) -> dict:
    return parse_card((rel / "README.md").read_text())


def test_load_dataset_every_config_and_split_matches_card(built: dict[str, Path]) -> None:
    datasets = pytest.importorskip("datasets")
    rel = built["rel"]
    meta = _card_meta(rel)
    release = load_manifest(rel).source["release"]
    assert [c["config_name"] for c in meta["configs"]] == ["sim", "real"]
    for info in meta["dataset_info"]:
        config = info["config_name"]
        loaded = datasets.load_dataset(str(rel), config,
                                       cache_dir=str(built["base"] / "hf-cache"))
        want = {s["name"]: s["num_examples"] for s in info["splits"]}
        assert {k: v.num_rows for k, v in loaded.items()} == want
        for split, ds in loaded.items():
            d = release["splits"][config][split]
            assert ds.num_rows == d["rows"]
            assert set(ds.unique("episode_id")) == set(d["episode_ids"])
            assert set(ds.unique("source")) == {config}
            row = ds.with_format("numpy")[0]
            assert row["state"].reshape(70, 3).dtype == np.float32
    sim_rows = sum(s["num_examples"] for s in meta["dataset_info"][0]["splits"])
    assert sim_rows == N_SIM * (T_SIM + 1)


def test_card_features_equal_datasets_own_rendering(built: dict[str, Path]) -> None:
    datasets = pytest.importorskip("datasets")
    rel = built["rel"]
    files = sorted((rel / "data").rglob("*.parquet"))
    want = datasets.Features.from_arrow_schema(pq.read_schema(files[0]))._to_yaml_list()
    assert [f["name"] for f in want] == current_schema().names + ["has_action"]
    for info in _card_meta(rel)["dataset_info"]:
        assert info["features"] == want


def test_hf_torch_format_trains_through_a_dataloader(built: dict[str, Path]) -> None:
    """Every config and split of the release collates in a real torch DataLoader as is."""
    datasets = pytest.importorskip("datasets")
    torch = pytest.importorskip("torch")
    rel = built["rel"]
    release = load_manifest(rel).source["release"]
    for config, by_split in release["splits"].items():
        loaded = datasets.load_dataset(str(rel), config,
                                       cache_dir=str(built["base"] / "hf-cache"))
        for split, ds in loaded.items():
            d = by_split[split]
            loader = torch.utils.data.DataLoader(ds.with_format("torch"), batch_size=7,
                                                 shuffle=True)
            rows = transitions = 0
            for batch in loader:
                assert batch["state"].shape[1:] == (210,)
                assert batch["left_active"].dtype == torch.bool
                has = batch["has_action"]
                transitions += int(has.sum())
                rows += len(has)
                # last rows: idle filler actions, and nothing else carries an action flag
                assert not batch["left_active"][~has].any()
                assert not batch["right_active"][~has].any()
                assert (batch["left_index"][~has] == 0).all()
                assert torch.isnan(batch["settle_time"][~has]).all()
            assert (rows, transitions) == (d["rows"], d["transitions"])


def test_splits_disjoint_cover_and_keep_runs_whole(built: dict[str, Path]) -> None:
    rel = built["rel"]
    m = load_manifest(rel)
    release = m.source["release"]
    seen: dict[int, str] = {}
    for config, by_split in release["splits"].items():
        assert set(by_split) <= set(SPLITS)
        for split, d in by_split.items():
            for e in d["episode_ids"]:
                assert e not in seen, f"episode {e} in {seen[e]} and {config}/{split}"
                seen[e] = f"{config}/{split}"
    assert set(seen) == set(m.episodes.id)
    sim_test = release["splits"]["sim"]["test"]["episodes"]
    assert sim_test == round(0.1 * N_SIM)
    # every recording (MPC run) of the real input lies in exactly one split
    by_run: dict[str, set[str]] = {}
    for e, src, rec in zip(m.episodes.id, m.episodes.source, m.episodes.recipe_id):
        if src == "real":
            by_run.setdefault(rec, set()).add(seen[e])
    assert len(by_run) == 8 and all(len(s) == 1 for s in by_run.values())
    assert "real/test" in {next(iter(s)) for s in by_run.values()}


def test_release_is_deterministic(built: dict[str, Path], tmp_path: Path) -> None:
    again = tmp_path / "again"
    r = _cli("release", built["sim"], built["real"], "--out", again, "--name", "rope-test",
             "--version", "0.1.0", "--no-figures", "--no-mcap")
    assert r.exit_code == 0, r.output
    a = load_manifest(built["rel"]).source["release"]["splits"]
    b = load_manifest(again).source["release"]["splits"]
    assert {c: {s: d["episode_ids"] for s, d in v.items()} for c, v in a.items()} == \
        {c: {s: d["episode_ids"] for s, d in v.items()} for c, v in b.items()}
    for config in a:
        for split in a[config]:
            for f in a[config][split]["files"]:
                assert (built["rel"] / f).read_bytes() == (again / f).read_bytes(), f


def test_release_is_a_valid_dataset_with_provenance(built: dict[str, Path]) -> None:
    rel = built["rel"]
    r = _cli("validate", rel)
    assert r.exit_code == 0, r.output
    ds = open_dataset(rel)
    m = ds.manifest
    release = m.source["release"]
    prov = release["provenance"]
    assert prov["schema_version"] == current_schema().version
    assert prov["seeds"]["generation"] == [7]
    assert [i["kind"] for i in prov["inputs"]] == ["sim", "real"]
    assert (rel / "recipes" / "quick.toml").read_text() == (
        Path(load_recipe("quick").source_path).read_text())
    # episode origin: the release id maps back to the input episode with the same states
    pos = m.episodes.id.index(m.episodes.id[-1])
    name, orig = release["origin"]["input"][pos], release["origin"]["episode_id"][pos]
    src = open_dataset(built["sim"] if name == "sim" else built["real"])
    np.testing.assert_array_equal(ds.episode(m.episodes.id[-1]).states, src.episode(orig).states)
    from dlo_data.stats import StatsAccumulator

    stats = json.loads((rel / "meta" / "stats.json").read_text())
    assert stats["all"].keys() == stats["train"].keys() == {"sim", "real"}
    train_sim = StatsAccumulator.from_dict(stats["train"]["sim"])
    assert train_sim.transitions == release["splits"]["sim"]["train"]["transitions"]
    assert StatsAccumulator.from_dict(stats["all"]["sim"]).transitions == N_SIM * T_SIM


def test_card_has_the_sections_and_numbers(built: dict[str, Path]) -> None:
    rel = built["rel"]
    text = (rel / "README.md").read_text()
    meta = _card_meta(rel)
    assert meta["task_categories"] == ["robotics"] and meta["size_categories"] == ["n<1K"]
    assert meta["pretty_name"] and meta["license"]
    configs = set(load_manifest(rel).source["release"]["splits"])
    assert ("real-robot" in meta["tags"]) == ("real" in configs)  # tags follow the configs
    assert ("simulation" in meta["tags"]) == ("sim" in configs)
    for section in ("## Structure", "## How it was made", "## Splits", "## Intended use and limits",
                    "## Citation", "## Provenance", "## Statistics"):
        assert section in text
    for f in current_schema().fields:
        assert f"| `{f.name}` |" in text
    assert "| `state` | `list<float32, 210>` | 70x3 | m |" in text
    assert "| stiffness | 0.005" in text and "| friction | 0.8 |" in text
    assert "S, U and J" in text and "ForwardDLO" in text
    m = load_manifest(rel)
    for config, by_split in m.source["release"]["splits"].items():
        for split, d in by_split.items():
            assert f"| `{config}` | `{split}` | {d['episodes']:,} | {d['transitions']:,} |" in text
    for fig in ("action_split", "delta_magnitude", "grasp_index", "examples"):
        assert f"](figures/{fig}.png)" in text
        assert (rel / "figures" / f"{fig}.png").stat().st_size > 10_000


def test_verify_passes_then_catches_tampering(built: dict[str, Path], tmp_path: Path) -> None:
    rel = built["rel"]
    r = _cli("verify", rel)
    assert r.exit_code == 0, r.output
    assert "OK" in r.output

    shard = tmp_path / "shard"
    shutil.copytree(rel, shard)
    f = shard / load_manifest(shard).source["release"]["splits"]["sim"]["train"]["files"][0]
    data = bytearray(f.read_bytes())
    data[len(data) // 2] ^= 0xFF
    f.write_bytes(bytes(data))
    r = _cli("verify", shard)
    assert r.exit_code == 1
    assert "data/sim/train-00000-of-00001.parquet" in r.output and "sha256" in r.output

    card = tmp_path / "card"
    shutil.copytree(rel, card)
    readme = card / "README.md"
    want = _card_meta(card)["dataset_info"][0]["splits"][0]["num_examples"]
    readme.write_text(readme.read_text().replace(f"num_examples: {want}\n",
                                                 f"num_examples: {want + 1}\n", 1))
    report = verify_release(card, check_mcap=False)
    assert not report.ok
    assert any(f"num_examples` is {want + 1} in the card but {want} in the files" in e
               for e in report.errors), report.errors  # the field itself, not two dicts
    assert any("README.md" in e and "sha256" in e for e in report.errors)

    extra = tmp_path / "extra"
    shutil.copytree(rel, extra)
    (extra / "data" / "sim" / "train-00009-of-00009.parquet").write_bytes(b"x")
    report = verify_release(extra, check_mcap=False)
    assert any("not listed" in e for e in report.errors)
    assert any("outside every split" in e or "files matching" in e for e in report.errors)


def test_verify_refuses_a_plain_dataset(built: dict[str, Path]) -> None:
    r = _cli("verify", built["sim"])
    assert r.exit_code != 0


def test_push_refuses_cleanly_without_token_or_network(
    built: dict[str, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    pytest.importorskip("huggingface_hub")
    from dlo_data.release.push import push_release

    monkeypatch.delenv("HF_TOKEN", raising=False)
    monkeypatch.delenv("HUGGING_FACE_HUB_TOKEN", raising=False)
    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)
    monkeypatch.setenv("HF_HOME", str(tmp_path / "hf"))
    monkeypatch.setattr("huggingface_hub.get_token", lambda: None)
    with pytest.raises(DloDataError, match="no Hugging Face token"):
        push_release(built["rel"], "someone/rope", verify=False)
    with pytest.raises(DloDataError, match="cannot reach"):
        push_release(built["rel"], "someone/rope", token="hf_fake", verify=False,
                     endpoint="http://127.0.0.1:9")
    assert not (built["rel"] / ".cache").exists()


def test_lerobot_export_layout(built: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "lerobot"
    r = _cli("export", "--format", "lerobot", built["rel"], "--out", out)
    assert r.exit_code == 0, r.output
    info = json.loads((out / "meta" / "info.json").read_text())
    m = load_manifest(built["rel"])
    assert info["codebase_version"] == "v3.0"
    assert info["total_episodes"] == m.n_episodes and info["total_frames"] == m.n_rows
    assert info["features"]["observation.state"]["shape"] == [210]
    assert info["features"]["action"]["names"][:4] == [
        "left_active", "left_index", "left_dx", "left_dy"]
    ranges = [tuple(map(int, v.split(":"))) for v in info["splits"].values()]
    assert ranges[0][0] == 0 and ranges[-1][1] == m.n_episodes
    data = pq.read_table(out / "data" / "chunk-000" / "file-000.parquet")
    assert data.num_rows == m.n_rows
    assert data.schema.field("observation.state").type.list_size == 210
    eps = pq.read_table(out / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
    assert eps.column("episode_index").to_pylist() == list(range(m.n_episodes))
    assert sum(eps.column("length").to_pylist()) == m.n_rows
    stats = json.loads((out / "meta" / "stats.json").read_text())
    assert set(stats) == set(info["features"])
    assert stats["observation.state"]["count"] == [m.n_rows]
    # the first episode's states equal the release's
    first = data.slice(0, eps.column("length")[0].as_py())
    eid = first.column("dlo.episode_id")[0].as_py()
    states = np.stack(first.column("observation.state").to_numpy(zero_copy_only=False))
    np.testing.assert_array_equal(states.reshape(-1, 70, 3),
                                  open_dataset(built["rel"]).episode(eid).states)
    # sim and real told apart by a feature; the real step time kept beside the frame clock
    assert info["features"]["dlo.is_real"]["dtype"] == "bool"
    ds = open_dataset(built["rel"])
    for eid, is_real, t, ts in zip(data.column("dlo.episode_id").to_pylist(),
                                   data.column("dlo.is_real").to_pylist(),
                                   data.column("dlo.timestamp").to_pylist(),
                                   data.column("frame_index").to_pylist()):
        assert is_real == (ds.manifest.episodes.source[ds.manifest.episodes.id.index(eid)]
                           == "real")
        assert t == ds.episode(eid).timestamps[ts]
    assert set(data.column("dlo.is_real").to_pylist()) == {True, False}
    pd = pytest.importorskip("pandas")
    tasks = pd.read_parquet(out / "meta" / "tasks.parquet")
    assert list(tasks["task_index"]) == list(range(info["total_tasks"]))
    assert all(isinstance(t, str) and "rope" in t for t in tasks.index)


def test_lerobot_dataset_opens_the_export(built: dict[str, Path], tmp_path: Path) -> None:
    pytest.importorskip("lerobot")
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    out = tmp_path / "lerobot"
    assert _cli("export", "--format", "lerobot", built["rel"], "--out", out).exit_code == 0
    ds = LeRobotDataset("local/dlo-rope", root=out)
    m = load_manifest(built["rel"])
    assert len(ds) == m.n_rows and ds.num_episodes == m.n_episodes
    item = ds[1]
    assert tuple(item["observation.state"].shape) == (210,) and tuple(item["action"].shape) == (8,)
    assert "rope" in item["task"]


def test_profiles_copied_and_run_ids_grouped(tmp_path: Path) -> None:
    real = tmp_path / "real"
    source = {"kind": "real", "format": "rgbd", "perception": "default"}
    with DatasetWriter(real, source=source) as w:
        for e in range(40):
            rec = random_episode(e, 3, seed=2, source="real", rope_id="blue")
            rec.recipe_id = "session-1"  # one recording holding many runs
            rec.meta = {"run_id": f"mpc-{e // 4}"}
            w.add(rec)
    rel = tmp_path / "REL"
    drop = ("HF_TOKEN", "HUGGING_FACE_HUB_TOKEN", "HF_HUB_OFFLINE")  # other tests may set it
    env = {k: v for k, v in os.environ.items() if k not in drop}
    env["HF_HOME"] = str(tmp_path / "hf-home")  # no stored token either
    r = subprocess.run([sys.executable, "-m", "dlo_data.cli", "release", str(real), "--out",
                        str(rel), "--no-figures", "--no-mcap", "--push", "me/rope"],
                       capture_output=True, text=True, env=env)
    assert r.returncode == 2, r.stderr  # built and verified, then the push refused cleanly
    assert "no Hugging Face token" in r.stderr and "Traceback" not in r.stderr
    assert (rel / "profiles" / "default.toml").is_file()
    m = load_manifest(rel)
    split_of = {e: s for s, d in m.source["release"]["splits"]["real"].items()
                for e in d["episode_ids"]}
    runs: dict[str, set[str]] = {}
    for e in m.episodes.id:
        runs.setdefault(m.episode_meta[str(e)]["run_id"], set()).add(split_of[e])
    assert len(runs) == 10 and all(len(v) == 1 for v in runs.values())
    assert "test" in split_of.values()
    assert verify_release(rel).ok


def test_overwrite_never_deletes_a_folder_that_is_not_a_release(
    built: dict[str, Path], tmp_path: Path
) -> None:
    from dlo_data.export.lerobot import export_lerobot
    from dlo_data.release.build import ReleaseOptions, build_release

    precious = tmp_path / "precious"
    precious.mkdir()
    (precious / "notes.txt").write_text("keep me")
    with pytest.raises(DloDataError, match="not empty"):
        build_release([built["sim"]], precious)
    with pytest.raises(DloDataError, match="not one"):
        build_release([built["sim"]], precious, ReleaseOptions(overwrite=True))
    with pytest.raises(DloDataError, match="only an earlier LeRobot export"):
        export_lerobot(built["sim"], precious, overwrite=True)
    with pytest.raises(DloDataError, match="already a release"):
        build_release([built["rel"]], tmp_path / "nested")
    assert (precious / "notes.txt").read_text() == "keep me"


def test_verify_holds_each_config_to_its_own_rules(built: dict[str, Path], tmp_path: Path
                                                   ) -> None:
    """verify runs validate's rules with each episode's own rules: those of the input it came
    from, else (an older release without that record) those of its config."""
    from dlo_data.records import ActionRules

    m = load_manifest(built["rel"])
    rel = m.source["release"]
    assert ActionRules.from_dict(rel["rules"]["sim"]).delta_max == 0.030  # the recipe's law
    assert verify_release(built["rel"], check_mcap=False, full=True).ok

    def edited(name: str, edit) -> Path:  # noqa: ANN001 - a function of the release block
        copy = tmp_path / name
        shutil.copytree(built["rel"], copy)
        doc = json.loads((copy / "manifest.json").read_text())
        edit(doc["source"]["release"])
        (copy / "manifest.json").write_text(json.dumps(doc))
        return copy

    def strict_real_input(r: dict) -> None:
        for inp in r["provenance"]["inputs"]:
            if inp["name"] == "real":
                inp["rules"] = ActionRules().to_dict()  # real deltas reach ~40 mm

    report = verify_release(edited("strict", strict_real_input), check_mcap=False)
    rule_errors = [e for e in report.errors if "delta_bounds" in e]
    assert rule_errors and all("data/real/" in e and "rules of input 'real'" in e
                               for e in rule_errors)
    assert "delta_bounds" in report.counts()

    def older(r: dict) -> None:  # no origin record: each config's rules hold
        r["origin"] = {}
        r["rules"]["real"] = ActionRules().to_dict()

    report = verify_release(edited("older", older), check_mcap=False)
    rule_errors = [e for e in report.errors if "delta_bounds" in e]
    assert rule_errors and all("data/real/" in e and "(real rules)" in e for e in rule_errors)


def test_verify_tolerates_the_resumable_upload_state(built: dict[str, Path], tmp_path: Path
                                                      ) -> None:
    rel = tmp_path / "rel"
    shutil.copytree(built["rel"], rel)
    state = rel / ".cache" / "huggingface" / "upload" / "README.md.metadata"
    state.parent.mkdir(parents=True)
    state.write_text("partial upload")  # what an interrupted upload_large_folder leaves
    report = verify_release(rel, check_mcap=False)
    assert report.ok, report.errors


def _export_many_files(src: Path, out: Path, monkeypatch: pytest.MonkeyPatch) -> dict:
    from dlo_data.export import lerobot

    monkeypatch.setattr(lerobot, "DATA_FILE_MB", 0.05)  # ~50 kB files: several of each kind
    return lerobot.export_lerobot(src, out)


def test_lerobot_export_rolls_files(built: dict[str, Path], tmp_path: Path,
                                    monkeypatch: pytest.MonkeyPatch) -> None:
    out = tmp_path / "lerobot"
    info = _export_many_files(built["rel"], out, monkeypatch)
    data_files = sorted(out.glob("data/chunk-*/file-*.parquet"))
    ep_files = sorted(out.glob("meta/episodes/chunk-*/file-*.parquet"))
    assert len(data_files) > 2 and len(ep_files) > 2
    eps = pq.ParquetDataset([str(p) for p in ep_files]).read()
    assert eps.column("episode_index").to_pylist() == list(range(info["total_episodes"]))
    for row in eps.select(["data/chunk_index", "data/file_index", "dataset_from_index",
                           "dataset_to_index", "episode_index"]).to_pylist():
        c, f = row["data/chunk_index"], row["data/file_index"]
        t = pq.read_table(out / f"data/chunk-{c:03d}/file-{f:03d}.parquet").to_pydict()
        idx = [i for i, e in zip(t["index"], t["episode_index"]) if e == row["episode_index"]]
        assert idx == list(range(row["dataset_from_index"], row["dataset_to_index"]))


def test_lerobot_dataset_opens_a_many_file_export(built: dict[str, Path], tmp_path: Path,
                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    pytest.importorskip("lerobot")
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    out = tmp_path / "lerobot"
    info = _export_many_files(built["rel"], out, monkeypatch)
    ds = LeRobotDataset("local/dlo-rope", root=out)
    assert len(ds) == info["total_frames"]
    last = ds[len(ds) - 1]
    assert int(last["episode_index"]) == info["total_episodes"] - 1 and bool(last["next.done"])


def test_lerobot_export_round_trips_through_ingest(built: dict[str, Path], tmp_path: Path
                                                   ) -> None:
    out = tmp_path / "lerobot"
    assert _cli("export", "--format", "lerobot", built["real"], "--out", out).exit_code == 0
    back = tmp_path / "back"
    r = _cli("ingest", out, "--format", "lerobot", "--out", back, "--no-progress")
    assert r.exit_code == 0, r.output
    src, got = open_dataset(built["real"]), open_dataset(back)
    assert got.n_episodes == src.n_episodes and got.n_transitions == src.n_transitions
    for a, b in zip(src.episodes(), got.episodes()):
        np.testing.assert_allclose(b.states, a.states, atol=1e-6)
        np.testing.assert_array_equal(b.active, a.active)
        np.testing.assert_array_equal(b.index, a.index)
        np.testing.assert_allclose(b.delta, a.delta, atol=1e-7)


def test_a_sim_only_release_speaks_of_simulation_only(built: dict[str, Path],
                                                      tmp_path: Path) -> None:
    rel = tmp_path / "SIMREL"
    r = _cli("release", built["sim"], "--out", rel, "--name", "sim-only", "--no-mcap")
    assert r.exit_code == 0, r.output
    text = (rel / "README.md").read_text()
    assert "No real data" in text and "MPC share" not in text and "**Real data**" not in text
    assert "real-robot" not in _card_meta(rel)["tags"]
    assert verify_release(rel, check_mcap=False).ok


def test_release_shards_are_checked_on_every_read(built: dict[str, Path], tmp_path: Path) -> None:
    """The release manifest records each shard's footer CRC-32, so a flipped byte in a release
    shard is refused by `open_dataset` (default verify), not read as data."""
    from dlo_data import open_dataset
    from dlo_data.errors import DloDataError

    rel = tmp_path / "rel"
    shutil.copytree(built["rel"], rel)
    m = load_manifest(rel)
    assert m.shards and all(s.footer_crc32 is not None for s in m.shards)
    f = rel / m.shards[0].parquet.path
    data = bytearray(f.read_bytes())
    data[len(data) // 3] ^= 0x01
    f.write_bytes(bytes(data))
    with pytest.raises(DloDataError):
        ds = open_dataset(rel)
        for e in ds.episode_ids:
            ds.episode(int(e))


def test_a_killed_release_leaves_nothing_for_the_next_one(built: dict[str, Path],
                                                         tmp_path: Path) -> None:
    """A SIGKILLed release's work folder (host + pid in its name) is removed by the next
    release of the same folder; a live build's and another host's are left alone."""
    import os
    import signal
    import socket
    import subprocess
    import sys
    import time

    from dlo_data.store.layout import TMP_PREFIX

    out = tmp_path / "REL"
    # a real release process, killed with SIGKILL once its work folder holds files
    proc = subprocess.Popen([sys.executable, "-m", "dlo_data.cli", "release", str(built["sim"]),
                             str(built["real"]), "--out", str(out), "--name", "k",
                             "--version", "0.1.0", "--no-figures"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    killed = out.with_name(f"{TMP_PREFIX}{socket.gethostname()}-{proc.pid}-{out.name}")
    for _ in range(600):
        if killed.is_dir() and any(killed.rglob("*")) or proc.poll() is not None:
            break
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()

    def leftovers() -> list[str]:  # its pool's workers, forked with its command line
        found = []
        for cmd in Path("/proc").glob("[0-9]*/cmdline"):
            try:
                if str(out).encode() in cmd.read_bytes():
                    found.append(cmd.parent.name)
            except OSError:
                continue
        return found

    for _ in range(100):
        if not leftovers():
            break
        time.sleep(0.05)
    assert not leftovers(), "the killed release's workers outlived it"
    if not killed.exists():  # the release finished first: leave such a folder by hand
        killed.mkdir()
        (killed / "part.arrow").write_bytes(b"x" * 1000)
    live = out.with_name(f"{TMP_PREFIX}{socket.gethostname()}-{os.getppid()}-{out.name}")
    live.mkdir()
    other_host = out.with_name(f"{TMP_PREFIX}elsewhere-{proc.pid}-{out.name}")
    other_host.mkdir()
    r = _cli("release", built["sim"], built["real"], "--out", out, "--name", "k",
             "--version", "0.1.0", "--no-figures", "--overwrite")
    assert r.exit_code == 0, r.output
    assert not killed.exists()
    assert live.is_dir() and other_host.is_dir()
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        ["REL", live.name, other_host.name])
