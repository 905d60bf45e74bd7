"""Small MCAP sources for the ingest tests, and the helpers that ingest them and read the
quarantine."""

import json

from mcap.reader import make_reader
from mcap.writer import Writer

from mmcd_data import schema
from mmcd_data.dataset.manifest import read_manifest
from mmcd_data.ingest.dataset import IngestConfig, run
from mmcd_data.mcap.trial_io import write_trial
from support.synthetic_trial import make_trial


def write_sources(folder, n=3, scenario="overtaking", agents=("ego", "cav1"), frames=4, start=0):
    trials = [
        make_trial(
            n_frames=frames,
            agents=agents,
            trial_id=schema.trial_id(scenario, start + i),
            scenario=scenario,
            hazard=True,
        )
        for i in range(n)
    ]
    for t in trials:
        write_trial(t, folder / f"{t.info.trial_id}.mcap")
    return trials


def ingest(src, out, **kw):
    return run(IngestConfig(sources=tuple(str(s) for s in src), out=str(out), progress=False, **kw))


def quarantine(out):
    return [json.loads(line) for line in (out / schema.QUARANTINE).read_text().splitlines()]


def leftovers(folder):
    return sorted(str(p) for p in folder.rglob("*.partial"))


def good_and_bad(tmp_path, bad_trial=None):
    write_sources(tmp_path / "src", 1)
    bad = tmp_path / "src" / "overtaking-0009.mcap"
    if bad_trial is not None:
        write_trial(bad_trial, bad)
    return bad


def assert_quarantined(tmp_path, bad, words, stage=None):
    report = ingest([tmp_path / "src"], tmp_path / "ds")
    assert report.trials == ["overtaking-0000"]
    assert {r["trial_id"] for r in read_manifest(tmp_path / "ds" / schema.MANIFEST)} == {
        "overtaking-0000"
    }
    entries = [q for q in quarantine(tmp_path / "ds") if q["path"] == str(bad)]
    assert len(entries) == 1, quarantine(tmp_path / "ds")
    assert words in entries[0]["problem"]
    if stage:
        assert entries[0]["stage"] == stage
    assert not (tmp_path / "ds" / "trials" / "overtaking-0009.mcap").exists()


def bad_trial(**kw):
    return make_trial(n_frames=3, trial_id="overtaking-0009", **kw)


def rewrite_mcap(src, dst, change):
    """Copy an MCAP message by message; `change(topic, log_time, data)` → (log_time, data) or None
    to drop."""
    with open(src, "rb") as f:
        reader = make_reader(f)
        summary, metadata = reader.get_summary(), list(reader.iter_metadata())
        messages = [
            (c.topic, m.log_time, m.data, m.channel_id)
            for _, c, m in reader.iter_messages(log_time_order=False)
        ]
    with open(dst, "wb") as f:
        w = Writer(f)
        w.start()
        sids = {
            s.id: w.register_schema(s.name, s.encoding, s.data) for s in summary.schemas.values()
        }
        cids = {
            c.id: w.register_channel(c.topic, c.message_encoding, sids[c.schema_id])
            for c in summary.channels.values()
        }
        for md in metadata:
            w.add_metadata(md.name, md.metadata)
        for topic, t, data, cid in messages:
            new = change(topic, t, data)
            if new is not None:
                w.add_message(cids[cid], new[0], new[1], new[0])
        w.finish()
