"""Ingest of our own MCAP trials as sources: file order kept (time going backwards is refused),
and a trial that synchronisation leaves unchanged comes out as the source's own bytes."""

from support.ingest_sources import (
    assert_quarantined,
    bad_trial,
    good_and_bad,
    ingest,
    rewrite_mcap,
    write_sources,
)

from mmcd_data import schema
from mmcd_data.dataset.manifest import read_manifest


def test_lidar_time_going_backwards_in_an_mcap_source_is_quarantined(tmp_path):
    bad = good_and_bad(tmp_path, bad_trial())
    orig = tmp_path / "orig.mcap"
    bad.rename(orig)
    swap = {100_000_000: 200_000_000, 200_000_000: 100_000_000}
    lidar = schema.topic(schema.TOPIC_LIDAR, schema.EGO)
    rewrite_mcap(orig, bad, lambda topic, t, d: (swap.get(t, t), d) if topic == lidar else (t, d))
    assert_quarantined(
        tmp_path, bad, "time goes backwards in lidar of ego at message 2", stage="validate"
    )


def test_unchanged_trial_is_the_source_bytes_and_a_sync_change_is_not(tmp_path):
    sources = write_sources(tmp_path / "src", 2, frames=5)
    ingest([tmp_path / "src"], tmp_path / "ds")
    for t in sources:
        name = f"{t.info.trial_id}.mcap"
        assert (tmp_path / "ds" / schema.TRIALS_DIR / name).read_bytes() == (
            tmp_path / "src" / name
        ).read_bytes()
    ingest([tmp_path / "src"], tmp_path / "cut", max_points=16)  # 64-point scans downsampled
    for t in sources:
        name = f"{t.info.trial_id}.mcap"
        assert (tmp_path / "cut" / schema.TRIALS_DIR / name).read_bytes() != (
            tmp_path / "src" / name
        ).read_bytes()
    rows = read_manifest(tmp_path / "cut" / schema.MANIFEST)
    assert len(rows) == 10


def test_shards_from_a_reused_source_equal_a_resumed_read_back(tmp_path):
    """The in-memory canonical view (poses given back from the source quaternions) gives the
    same shard bytes as reading the canonical trials back (a resumed run)."""
    write_sources(tmp_path / "src", 2, frames=4)
    ingest([tmp_path / "src"], tmp_path / "ds")
    shards = sorted((tmp_path / "ds" / schema.SHARDS_DIR).glob("*.tar"))
    first = {p.name: p.read_bytes() for p in shards}
    for p in shards:
        p.unlink()
    (tmp_path / "ds" / schema.MANIFEST).unlink()
    ingest(
        [tmp_path / "src"], tmp_path / "ds"
    )  # trials known: samples come from the canonical files
    assert {
        p.name: p.read_bytes() for p in sorted((tmp_path / "ds" / schema.SHARDS_DIR).glob("*.tar"))
    } == first
