"""`mmcd-data ingest` end to end on small synthetic trials written with the MCAP writer
(docs/data-contract.md §3, docs/reliability.md)."""

from support.ingest_sources import assert_quarantined, bad_trial, good_and_bad, ingest, leftovers, quarantine, rewrite_mcap, write_sources
import json
import tarfile

import numpy as np
import pytest
import webdataset as wds
import yaml
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from mcap.reader import make_reader
from mcap.writer import Writer
from support.synthetic_trial import make_jpeg, make_trial

from mmcd_data import schema
from mmcd_data.dataset.manifest import read_manifest
from mmcd_data.dataset.samples import decode_npy
from mmcd_data.errors import UserError
from mmcd_data.ingest.dataset import IngestConfig, run
from mmcd_data.mcap.readback import as_trial, frames_rematch_themselves
from mmcd_data.mcap.trial_io import write_trial










def test_round_trip_read_back_with_webdataset(tmp_path):
    trials = write_sources(tmp_path / "src", 2) + write_sources(
        tmp_path / "src", 1, scenario="left_turn", frames=3
    )
    report = ingest([tmp_path / "src"], tmp_path / "ds")
    ds = tmp_path / "ds"
    rows = read_manifest(ds / schema.MANIFEST)
    assert report.samples == len(rows) == 2 * 4 + 3
    assert sorted(p.stem for p in (ds / schema.TRIALS_DIR).glob("*.mcap")) == sorted(
        t.info.trial_id for t in trials
    )
    urls = sorted(str(p) for p in (ds / schema.SHARDS_DIR).glob("*.tar"))
    got = list(wds.WebDataset(urls, shardshuffle=False))
    keys = [g["__key__"] for g in got]
    assert sorted(keys) == sorted(r["key"] for r in rows) and len(set(keys)) == len(keys)
    by_key = {g["__key__"]: g for g in got}
    for t in trials:
        for f in t.frames:
            sample = by_key[schema.sample_key(t.info.trial_id, f.index)]
            for agent, af in f.agents.items():
                assert np.array_equal(decode_npy(sample[f"{agent}.lidar.npy"]), af.lidar)
                assert sample[f"{agent}.rgb.jpg"] == af.rgb_jpeg
            meta = json.loads(sample["meta.json"])
            assert meta["brake"] == f.action["brake"] == int(sample["brake.cls"])
            assert np.allclose(meta["agents"]["cav1"]["pose"], f.agents["cav1"].pose, atol=1e-9)
    row = rows[0]
    assert row["agents"] == ["ego", "cav1"] and row["modalities"] == ["lidar", "rgb"]
    with open(ds / row["shard"], "rb") as fh:
        fh.seek(row["offset"])
        assert tarfile.TarInfo.frombuf(fh.read(512), "utf-8", "strict").name.startswith(
            row["key"] + "."
        )


def test_card_front_matter_and_statistics(tmp_path):
    write_sources(tmp_path / "src", 2)
    ingest([tmp_path / "src"], tmp_path / "ds", max_points=4096, comm_range_m=120.0)
    text = (tmp_path / "ds" / "README.md").read_text()
    front = yaml.safe_load(text.split("---\n")[1])
    assert front["license"] and front["task_categories"]
    assert front["configs"][0]["data_files"][0]["path"] == ["shards/*.tar"]
    assert front["dataset_info"]["splits"][0]["num_examples"] == 8
    assert {f["name"] for f in front["dataset_info"]["features"]} >= {
        "ego.rgb.jpg",
        "ego.lidar.npy",
        "meta.json",
        "brake.cls",
    }
    for section in ("## Structure", "## Fields", "## Splits", "## Creation", "## Limitations"):
        assert section in text
    assert "| overtaking | 2 | 2 | 8 | 4 | 50.0 % | 2.00 |" in text
    assert "4096" in text and "120.0" in text and "brake_raw ≥ 0.5" in text
    assert (
        "| overtaking | 4 | 4 | 4 |" in text
    )  # hazard: 4 brake frames, ego blind in all, cav1 sees more
    config = json.loads((tmp_path / "ds" / schema.RESOLVED_CONFIG).read_text())
    assert config["sync"]["max_points"] == 4096


def test_same_sources_same_bytes_and_workers_agree(tmp_path):
    write_sources(tmp_path / "src", 3)
    ingest([tmp_path / "src"], tmp_path / "a")
    ingest([tmp_path / "src"], tmp_path / "b", workers=2)
    for rel in [
        schema.MANIFEST,
        schema.DATASET_CARD,
        *(f"shards/{p.name}" for p in (tmp_path / "a/shards").glob("*.tar")),
        *(f"trials/{p.name}" for p in (tmp_path / "a/trials").glob("*.mcap")),
    ]:
        assert (tmp_path / "a" / rel).read_bytes() == (tmp_path / "b" / rel).read_bytes(), rel


def test_shards_sized_for_every_rank_and_worker(tmp_path):
    write_sources(tmp_path / "src", 3, frames=6)
    ingest([tmp_path / "src"], tmp_path / "ds", samples_per_shard=100, min_shards=4)
    shards = sorted((tmp_path / "ds" / "shards").glob("*.tar"))
    assert len(shards) >= 4 and shards[0].name == "overtaking-00000.tar"


def test_rerun_resumes_without_duplicates(tmp_path):
    write_sources(tmp_path / "src", 2)
    first = ingest([tmp_path / "src"], tmp_path / "ds")
    manifest = (tmp_path / "ds" / schema.MANIFEST).read_bytes()
    again = ingest([tmp_path / "src"], tmp_path / "ds")
    assert sorted(again.skipped) == sorted(first.built) and not again.built
    assert (tmp_path / "ds" / schema.MANIFEST).read_bytes() == manifest
    write_sources(tmp_path / "more", 1, start=2)  # a new source is added, the old ones are kept
    more = ingest([tmp_path / "src", tmp_path / "more"], tmp_path / "ds")
    assert more.built == ["overtaking-0002"] and len(more.trials) == 3
    rows = read_manifest(tmp_path / "ds" / schema.MANIFEST)
    assert len(rows) == 12 and len({r["key"] for r in rows}) == 12
    changed = make_trial(
        n_frames=2, trial_id="overtaking-0000"
    )  # a source whose content changed is rebuilt
    write_trial(changed, tmp_path / "src" / "overtaking-0000.mcap")
    rebuilt = ingest([tmp_path / "src", tmp_path / "more"], tmp_path / "ds")
    assert rebuilt.built == ["overtaking-0000"]
    rows = read_manifest(tmp_path / "ds" / schema.MANIFEST)
    assert sum(r["trial_id"] == "overtaking-0000" for r in rows) == 2 and len(rows) == 10
    assert leftovers(tmp_path / "ds") == []


def test_rerun_with_other_settings_refuses_stale_trials(tmp_path):
    write_sources(tmp_path / "src", 1)
    write_sources(tmp_path / "other", 1, start=5)
    ingest([tmp_path / "src", tmp_path / "other"], tmp_path / "ds")
    with pytest.raises(UserError, match="other sync settings"):
        ingest([tmp_path / "src"], tmp_path / "ds", max_points=16)
    rebuilt = ingest([tmp_path / "src", tmp_path / "other"], tmp_path / "ds", max_points=16)
    assert len(rebuilt.built) == 2


def test_duplicate_trial_id_second_is_quarantined(tmp_path):
    write_sources(tmp_path / "a", 1)
    write_trial(make_trial(n_frames=3, trial_id="overtaking-0000"), tmp_path / "b.mcap")
    report = ingest([tmp_path / "a", tmp_path / "b.mcap"], tmp_path / "ds")
    assert report.trials == ["overtaking-0000"]
    (q,) = quarantine(tmp_path / "ds")
    assert q["path"].endswith("b.mcap") and "duplicate trial_id overtaking-0000" in q["problem"]
    assert len(read_manifest(tmp_path / "ds" / schema.MANIFEST)) == 4  # the first source's 4 frames


def test_interrupted_run_leaves_no_half_written_file(tmp_path, monkeypatch):
    write_sources(tmp_path / "src", 3)
    import mmcd_data.dataset.shards as shards

    calls = {"n": 0}
    real_write = shards._HashingWriter.write

    def failing_write(self, data):
        calls["n"] += 1
        if calls["n"] == 3:  # mid-way through the second shard
            raise KeyboardInterrupt
        real_write(self, data)

    monkeypatch.setattr(shards._HashingWriter, "write", failing_write)
    with pytest.raises(KeyboardInterrupt):
        ingest([tmp_path / "src"], tmp_path / "ds", samples_per_shard=2, min_shards=1)
    ds = tmp_path / "ds"
    assert leftovers(ds) == []
    assert not (ds / schema.MANIFEST).exists()
    for p in ds.rglob("*.tar"):
        with tarfile.open(p) as tar:
            tar.getmembers()  # every shard that exists is whole
    monkeypatch.setattr(shards._HashingWriter, "write", real_write)
    report = ingest([tmp_path / "src"], ds, samples_per_shard=2, min_shards=1)
    assert report.skipped and report.samples == 12
    ingest([tmp_path / "src"], tmp_path / "clean", samples_per_shard=2, min_shards=1)
    assert (ds / schema.MANIFEST).read_bytes() == (
        tmp_path / "clean" / schema.MANIFEST
    ).read_bytes()


def test_nothing_ingestable_leaves_no_output(tmp_path):
    (tmp_path / "src").mkdir()
    (tmp_path / "src" / "junk.mcap").write_bytes(b"\x89MCAP0\r\n" + b"junk" * 10)
    with pytest.raises(UserError, match="nothing ingested.*junk.mcap"):
        ingest([tmp_path / "src" / "junk.mcap"], tmp_path / "ds")
    assert not (tmp_path / "ds").exists()


# --- bad input: each in its own test, the good trial of the same run still written ---------------






def test_bad_truncated_mcap(tmp_path):
    bad = good_and_bad(tmp_path, bad_trial())
    bad.write_bytes(bad.read_bytes()[: bad.stat().st_size // 2])
    assert_quarantined(tmp_path, bad, "truncated", stage="load")


def test_bad_corrupt_jpeg(tmp_path):
    t = bad_trial()
    t.frames[1].agents["cav1"].rgb_jpeg = make_jpeg(5)[:100] + bytes(200) + b"\xff\xd9"
    assert_quarantined(tmp_path, good_and_bad(tmp_path, t), "corrupt JPEG", stage="validate")


@pytest.mark.parametrize("value", [np.nan, np.inf])
def test_bad_non_finite_points(tmp_path, value):
    t = bad_trial()
    t.frames[2].agents["ego"].lidar[5, 1] = value
    assert_quarantined(tmp_path, good_and_bad(tmp_path, t), "NaN or infinite", stage="validate")




def test_bad_time_going_backwards(tmp_path):
    bad = good_and_bad(tmp_path, bad_trial())
    orig = tmp_path / "orig.mcap"
    bad.rename(orig)
    swap = {100_000_000: 200_000_000, 200_000_000: 100_000_000}
    rewrite_mcap(
        orig,
        bad,
        lambda topic, t, d: (swap.get(t, t), d) if topic == schema.TOPIC_ACTION else (t, d),
    )
    assert_quarantined(tmp_path, bad, "time goes backwards in ego action", stage="validate")


def test_bad_missing_ego_stream(tmp_path):
    t = bad_trial()
    for f in t.frames:
        f.agents["ego"].lidar = f.agents["ego"].rgb_jpeg = None
    assert_quarantined(tmp_path, good_and_bad(tmp_path, t), "missing ego stream", stage="validate")


def test_bad_collaborator_without_pose(tmp_path):
    bad = good_and_bad(tmp_path, bad_trial())
    orig = tmp_path / "orig.mcap"
    bad.rename(orig)

    def drop_cav1_pose(topic, t, data):
        if topic != schema.TOPIC_TF:
            return t, data
        msg = FrameTransforms()
        msg.ParseFromString(data)
        keep = [tf for tf in msg.transforms if tf.child_frame_id != "cav1/base_link"]
        del msg.transforms[:]
        msg.transforms.extend(keep)
        return t, msg.SerializeToString()

    rewrite_mcap(orig, bad, drop_cav1_pose)
    assert_quarantined(
        tmp_path, bad, "collaborator cav1 has sensor data but no pose", stage="validate"
    )


def test_frames_dropped_for_missing_ego_action_are_reported(tmp_path):
    bad = good_and_bad(tmp_path, bad_trial())
    orig = tmp_path / "orig.mcap"
    bad.rename(orig)
    rewrite_mcap(
        orig,
        bad,
        lambda topic, t, d: None if topic == schema.TOPIC_ACTION and t == 100_000_000 else (t, d),
    )
    report = ingest([tmp_path / "src"], tmp_path / "ds")
    assert report.trials == ["overtaking-0000", "overtaking-0009"]
    rows = [
        r
        for r in read_manifest(tmp_path / "ds" / schema.MANIFEST)
        if r["trial_id"] == "overtaking-0009"
    ]
    assert [r["t_ns"] for r in rows] == [0, 200_000_000] and [r["frame"] for r in rows] == [0, 1]
    (q,) = quarantine(tmp_path / "ds")
    assert (
        q["stage"] == "sync"
        and "no ego action" in q["problem"]
        and q["trial_id"] == "overtaking-0009"
    )
    again = ingest(
        [tmp_path / "src"], tmp_path / "ds"
    )  # resumed: the dropped frame is still reported
    assert again.skipped and quarantine(tmp_path / "ds") == [q]


def test_staged_samples_equal_the_canonical_file_read_back(tmp_path):
    """Stage 2 copies samples encoded in memory (mmcd_data/mcap/readback.py) instead of re-reading
    the MCAP it just wrote: they must be the bytes the file gives, with rotations, late sensors,
    non-finite and numpy values in the action, and a LiDAR budget that bites."""
    from support.synthetic_trial import make_recording

    from mmcd_data.dataset.samples import trial_samples
    from mmcd_data.mcap.readback import as_recording
    from mmcd_data.mcap.trial_io import read_recording
    from mmcd_data.recording.sync import SyncConfig, synchronise

    rec = make_recording(
        n_frames=5, agents=("ego", "cav1", "uav1"), jitter_ns=20_000_000, n_points=300
    )
    for i, s in enumerate(rec.poses["cav1"]):
        c, si = np.cos(0.3 * i + 0.1), np.sin(0.3 * i + 0.1)
        s.value[:3, :3] = [[c, -si, 0], [si, c, 0], [0, 0, 1]]
    rec.actions[1].value.update(
        ttc=float("inf"), actor=np.int64(3), hazard_xy=np.array([1.5, -2.25])
    )
    cfg = SyncConfig(max_points=100)
    trial = synchronise(rec, cfg)
    write_trial(trial, tmp_path / "t.mcap")
    from_file = list(trial_samples(synchronise(read_recording(tmp_path / "t.mcap"), cfg)))
    in_memory = list(trial_samples(synchronise(as_recording(trial, "t.mcap"), cfg)))
    assert from_file == in_memory
    assert frames_rematch_themselves(trial, cfg)  # the direct view below is taken, not the fallback
    assert list(trial_samples(as_trial(trial, "t.mcap", cfg))) == from_file
    assert json.loads(in_memory[1]["meta.json"])["action"]["ttc"] is None


def test_canonical_view_falls_back_when_frames_would_rematch(tmp_path):
    """Frames closer than the tolerance (a forced 0.2 s here) or an ego sensor missing at a frame:
    re-synchronising the file is not an identity, and `as_trial` synchronises as the file would."""
    from support.synthetic_trial import make_recording

    from mmcd_data.dataset.samples import trial_samples
    from mmcd_data.mcap.trial_io import read_recording
    from mmcd_data.recording.sync import SyncConfig, synchronise

    trial = synchronise(make_recording(n_frames=5, agents=("ego", "cav1")), SyncConfig())
    write_trial(trial, tmp_path / "t.mcap")
    wide = SyncConfig(tolerance_s=0.2)
    assert not frames_rematch_themselves(trial, wide)
    from_file = list(trial_samples(synchronise(read_recording(tmp_path / "t.mcap"), wide)))
    assert list(trial_samples(as_trial(trial, "t.mcap", wide))) == from_file
    trial.frames[2].agents["ego"].rgb_jpeg = None
    assert not frames_rematch_themselves(trial, SyncConfig())


def test_interrupted_worker_mid_trial_leaves_no_half_written_file(tmp_path, monkeypatch):
    """An interrupt inside a worker process while it writes a canonical trial (workers=2)."""
    import mmcd_data.ingest.per_source as stage1

    write_sources(tmp_path / "src", 4)
    real = stage1.write_trial

    def half_then_interrupt(trial, path, *args, **kwargs):
        if trial.info.trial_id == "overtaking-0002":
            with open(path, "wb") as f:
                f.write(b"\x89MCAP0\r\n half a trial")
            raise KeyboardInterrupt
        real(trial, path, *args, **kwargs)

    monkeypatch.setattr(stage1, "write_trial", half_then_interrupt)
    with pytest.raises(KeyboardInterrupt):
        ingest([tmp_path / "src"], tmp_path / "ds", workers=2)
    ds = tmp_path / "ds"
    assert leftovers(ds) == [] and not (ds / schema.MANIFEST).exists()
    assert not (ds / "trials" / "overtaking-0002.mcap").exists()
    monkeypatch.setattr(stage1, "write_trial", real)
    report = ingest([tmp_path / "src"], ds, workers=2)
    assert report.trials == [f"overtaking-{i:04d}" for i in range(4)] and report.samples == 16


def test_dataset_inside_the_source_folder_is_not_read_as_a_source(tmp_path):
    write_sources(tmp_path / "src", 2)
    first = ingest([tmp_path / "src"], tmp_path / "src" / "ds")
    again = ingest([tmp_path / "src"], tmp_path / "src" / "ds")
    assert (
        sorted(again.skipped) == sorted(first.built) and quarantine(tmp_path / "src" / "ds") == []
    )


def test_one_read_gives_the_fingerprint_of_the_file(tmp_path):
    """Our own MCAP source is read once: the fingerprint taken with that read is the file's
    `fingerprint` (so resumed runs recognise trials fingerprinted before), and the bytes are the
    file's."""
    from mmcd_data.ingest.per_source import fingerprint, read_and_fingerprint

    write_trial(make_trial(), tmp_path / "t.mcap")
    digest, content = read_and_fingerprint(tmp_path / "t.mcap")
    assert (
        digest == fingerprint(tmp_path / "t.mcap") and content == (tmp_path / "t.mcap").read_bytes()
    )
