"""Our MCAP profile (docs/data-contract.md §2.1): deterministic bytes, readable by plain mcap +
Foxglove schemas, exact round trip, and clear errors for damaged files."""

from __future__ import annotations

import json

import numpy as np
import pytest
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from mcap.decoder import DecoderFactory as McapDecoderFactory
from mcap.reader import make_reader
from mcap.writer import Writer
from mcap_protobuf.decoder import DecoderFactory
from support.synthetic_trial import make_trial

from mmcd_data import schema
from mmcd_data.errors import DataError
from mmcd_data.mcap import profile as mp
from mmcd_data.mcap.check import check_mcap
from mmcd_data.mcap.trial_io import read_recording, write_trial

FOXGLOVE = {
    c.DESCRIPTOR.full_name: c
    for c in (CompressedImage, FrameTransforms, PointCloud, CameraCalibration)
}


class JsonDecoderFactory(McapDecoderFactory):
    def decoder_for(self, message_encoding, schema):
        return json.loads if message_encoding == "json" else None


def general_trial(n_frames: int = 3, **kw):
    """The synthetic trial with general values (random rotations, a -0.0, an infinite TTC) and
    the hazard's hit counts: what a round trip must keep exactly."""
    return make_trial(n_frames, hazard=True, **({"seed": 0} | kw))


@pytest.fixture
def trial_file(tmp_path):
    trial = general_trial()
    path = tmp_path / "t.mcap"
    write_trial(trial, path)
    return trial, path


def test_same_trial_gives_same_bytes(tmp_path, trial_file):
    trial, path = trial_file
    write_trial(general_trial(), tmp_path / "again.mcap")
    assert path.read_bytes() == (tmp_path / "again.mcap").read_bytes()
    assert path.read_bytes() != _written(tmp_path, general_trial(seed=1))
    assert not list(tmp_path.glob(".*partial"))


def _written(tmp_path, trial) -> bytes:
    p = tmp_path / "other.mcap"
    write_trial(trial, p)
    return p.read_bytes()


def test_plain_mcap_reader_crcs_summary_and_foxglove_decoding(trial_file):
    trial, path = trial_file
    with open(path, "rb") as f:
        reader = make_reader(
            f, validate_crcs=True, decoder_factories=[DecoderFactory(), JsonDecoderFactory()]
        )
        summary = reader.get_summary()
        counts: dict[str, int] = {}
        times = []
        decoded = {}
        for sch, channel, message, proto in reader.iter_decoded_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            times.append(message.log_time)
            assert message.publish_time == message.log_time
            if channel.message_encoding == "protobuf":
                # the schema in the file decodes it, and so do the Foxglove classes themselves
                cls = FOXGLOVE[sch.name]
                assert type(proto).DESCRIPTOR.full_name == sch.name
                assert cls.FromString(message.data).SerializeToString() == proto.SerializeToString()
                proto = cls.FromString(message.data)
            decoded.setdefault(channel.topic, proto)
        md = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    stats = summary.statistics
    assert stats.message_count == sum(counts.values())
    assert (stats.message_start_time, stats.message_end_time) == (min(times), max(times))
    by_topic = {summary.channels[c].topic: n for c, n in stats.channel_message_counts.items()}
    assert by_topic == counts
    assert all(
        c.compression == "zstd" and c.uncompressed_size <= schema.MCAP_CHUNK_SIZE
        for c in summary.chunk_indexes
    )
    assert md[schema.METADATA_TRIAL] == trial.info.as_metadata()
    assert isinstance(decoded["/ego/camera/front"], CompressedImage)
    assert decoded["/ego/camera/front"].format == "jpeg"
    assert decoded["/cav1/camera/front"].frame_id == "cav1/camera_front"
    cloud = decoded["/cav1/lidar"]
    assert isinstance(cloud, PointCloud) and cloud.point_stride == 16
    assert [f.name for f in cloud.fields] == ["x", "y", "z", "intensity"]
    tf = decoded["/tf"]
    assert isinstance(tf, FrameTransforms)
    pairs = {(t.parent_frame_id, t.child_frame_id) for t in tf.transforms}
    assert {
        ("world", "ego/base_link"),
        ("ego/base_link", "ego/lidar"),
        ("cav1/base_link", "cav1/camera_front"),
    } <= pairs
    action_schema = json.loads(
        next(s for s in summary.schemas.values() if s.name == "mmcd.Action").data
    )
    assert set(schema.ACTION_KEYS) <= set(action_schema["properties"])
    assert decoded["/ego/state"]["speed"] == trial.frames[0].agents["ego"].speed
    assert check_mcap(path) == []


def test_round_trip_is_exact(trial_file):
    trial, path = trial_file
    rec = read_recording(path)
    assert rec.info == trial.info
    assert rec.agents == ["ego", "cav1"]
    for agent in rec.agents:
        assert [s.t_ns for s in rec.lidar[agent]] == [f.t_ns for f in trial.frames]
        for frame, img, pts, pose, speed in zip(
            trial.frames, rec.images[agent], rec.lidar[agent], rec.poses[agent], rec.speeds[agent]
        ):
            obs = frame.agents[agent]
            assert img.value == obs.rgb_jpeg
            assert pts.value.dtype == np.float32 and pts.value.tobytes() == obs.lidar.tobytes()
            assert np.allclose(pose.value, obs.pose, rtol=0, atol=1e-9)
            assert speed.value == obs.speed
        assert rec.cameras[agent] == trial.cameras[agent]
        assert np.allclose(rec.lidar_mounts[agent], trial.lidar_mounts[agent], rtol=0, atol=1e-12)
        assert np.allclose(rec.camera_mounts[agent], trial.camera_mounts[agent], rtol=0, atol=1e-12)
    first, brake = rec.actions[0].value, rec.actions[1].value
    assert brake == trial.frames[1].action
    assert first["ttc_s"] is None  # infinite TTC is written as JSON null
    assert [h.value for h in rec.hazard] == [f.hazard for f in trial.frames]


def test_chunks_stay_under_one_mib(tmp_path):
    trial = general_trial(n_frames=6, n_points=30_000)  # 480 KB per cloud: several chunks
    path = tmp_path / "big.mcap"
    write_trial(trial, path)
    with open(path, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    assert len(chunks) > 3
    assert max(c.uncompressed_size for c in chunks) <= schema.MCAP_CHUNK_SIZE
    assert check_mcap(path) == []
    rec = read_recording(path)
    assert rec.lidar["cav1"][5].value.tobytes() == trial.frames[5].agents["cav1"].lidar.tobytes()


def test_no_hazard_channel_when_trial_has_none(tmp_path):
    trial = general_trial()
    for f in trial.frames:
        f.hazard = None
    write_trial(trial, tmp_path / "t.mcap")
    rec = read_recording(tmp_path / "t.mcap")
    assert rec.hazard == [] and len(rec.actions) == 3


def test_truncated_file_names_the_path(trial_file):
    _, path = trial_file
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(DataError) as err:
        read_recording(path)
    assert (
        err.value.path == str(path)
        and str(path) in str(err.value)
        and "truncated" in err.value.problem
    )
    problems = check_mcap(path)
    assert len(problems) == 1 and str(path) in problems[0]


def test_flipped_byte_fails_crc(trial_file):
    _, path = trial_file
    data = bytearray(path.read_bytes())
    data[len(data) // 3] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(DataError):
        read_recording(path)
    assert check_mcap(path)


def test_summary_statistics_mismatch_is_reported(tmp_path):
    """A file whose summary lies (written by hand: statistics from a different count)."""
    path = tmp_path / "lie.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("x", "jsonschema", b"{}")
        cid = w.register_channel("/x", "json", sid)
        w.add_message(cid, 1, b"{}", 1)
        w._Writer__statistics.message_count = 5  # the summary now disagrees with the data
        w.finish()
    problems = check_mcap(path)
    assert any("message_count = 5" in p for p in problems)


def test_missing_trial_metadata_and_missing_file(tmp_path):
    path = tmp_path / "plain.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        w.finish()
    with pytest.raises(DataError, match="mmcd.trial"):
        read_recording(path)
    with pytest.raises(DataError, match="cannot read"):
        read_recording(tmp_path / "absent.mcap")


def test_wrong_pointcloud_layout_is_refused(tmp_path, monkeypatch):
    bad = tuple(
        (n, o, mp.PackedElementField.FLOAT64 if n == "intensity" else t)
        for n, o, t in mp.LIDAR_FIELDS
    )
    monkeypatch.setattr(mp, "LIDAR_FIELDS", bad)
    write_trial(general_trial(), tmp_path / "t.mcap")
    monkeypatch.undo()
    with pytest.raises(DataError, match="PointCloud layout"):
        read_recording(tmp_path / "t.mcap")


def test_writer_refuses_wrong_lidar_dtype(tmp_path):
    trial = general_trial()
    trial.frames[0].agents["ego"].lidar = trial.frames[0].agents["ego"].lidar.astype(np.float64)
    with pytest.raises(ValueError, match="float32"):
        write_trial(trial, tmp_path / "t.mcap")
    assert not list(tmp_path.iterdir())


def _hand_written(path, topic, kind, payloads):
    """An MCAP with our metadata and one channel of the profile carrying `payloads` (t, bytes)."""
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        name, encoding, data = mp.schema_record(kind)
        cid = w.register_channel(
            topic, mp.message_encoding(kind), w.register_schema(name, encoding, data)
        )
        w.add_metadata(schema.METADATA_TRIAL, general_trial().info.as_metadata())
        for t, payload in payloads:
            w.add_message(cid, t, payload, t)
        w.finish()


def test_undecodable_message_names_topic_and_time(tmp_path):
    _hand_written(tmp_path / "bad.mcap", "/ego/lidar", mp.LIDAR, [(5, b"\xff\xff\xff garbage")])
    with pytest.raises(DataError, match=r"undecodable message on /ego/lidar at t=5"):
        read_recording(tmp_path / "bad.mcap")
    assert check_mcap(tmp_path / "bad.mcap") == []  # intact as a file: only decoding finds it


def test_streams_keep_file_order(tmp_path):
    _hand_written(
        tmp_path / "back.mcap", "/ego/state", mp.STATE, [(20, b'{"speed":1}'), (10, b'{"speed":2}')]
    )
    rec = read_recording(tmp_path / "back.mcap")
    assert [s.t_ns for s in rec.speeds["ego"]] == [20, 10]  # left for validation to refuse


# --- the writer: same bytes as mcap's own Writer; a canonical trial rewrites bit-identically ----
def _reference_write(trial, path):
    """The trial written through `mcap.writer.Writer` with the profile's chunk rule (a chunk is
    closed before a message would push it past 1 MiB), as the project wrote it before."""
    from mcap.writer import CompressionType

    from mmcd_data.mcap import trial_io

    class Reference:
        def __init__(self, stream, layout):
            self.w = Writer(
                stream,
                chunk_size=schema.MCAP_CHUNK_SIZE,
                compression=CompressionType.ZSTD,
                enable_crcs=True,
                enable_data_crcs=True,
            )
            self.w.start(profile=schema.MCAP_PROFILE, library=mp.LIBRARY)
            self.pending, self.channels, sids = 0, {}, {}
            for agent, kind in layout:
                if kind not in sids:
                    sids[kind] = self.w.register_schema(*mp.schema_record(kind))
                    self.pending += 9 + 2 + sum(4 + len(x) for x in mp.schema_record(kind))
                topic = trial_io._topic(agent, kind)
                self.channels[(agent, kind)] = self.w.register_channel(
                    topic, mp.message_encoding(kind), sids[kind]
                )
                self.pending += 9 + 2 + 2 + 4 + len(topic) + 4 + len(mp.message_encoding(kind)) + 4

        def metadata(self, name, values):
            self.w.add_metadata(name, values)

        def message(self, agent, kind, t, seq, data):
            size = 31 + len(data)
            if self.pending and self.pending + size > schema.MCAP_CHUNK_SIZE:
                self.w.flush()
                self.pending = 0
            self.w.add_message(self.channels[(agent, kind)], t, data, t, seq)
            self.pending = (
                0 if self.pending + size > schema.MCAP_CHUNK_SIZE else self.pending + size
            )

    with open(path, "wb") as f:
        w = Reference(f, trial_io.channel_layout(trial))
        w.metadata(schema.METADATA_TRIAL, trial.info.as_metadata())
        for frame in trial.frames:
            trial_io._write_frame(w, trial, frame, None)
        w.w.finish()


@pytest.mark.parametrize("points", [100, 40_000, 70_000])  # 70k points: a LiDAR message over 1 MiB
def test_writer_bytes_equal_mcap_library_writer(tmp_path, points):
    trial = general_trial(n_frames=4, n_points=points)
    write_trial(trial, tmp_path / "ours.mcap")
    _reference_write(trial, tmp_path / "mcap.mcap")
    assert (tmp_path / "ours.mcap").read_bytes() == (tmp_path / "mcap.mcap").read_bytes()
    assert check_mcap(tmp_path / "ours.mcap") == []


def _synchronised(path, sync, chunks):
    from mmcd_data.recording.sync import synchronise

    return synchronise(read_recording(path, chunks), sync)


def _quaternions_only(chunks):
    from mmcd_data.mcap.profile import SourceChunks

    only = SourceChunks()
    only.quaternions.update(chunks.quaternions)
    return only


def test_canonical_trial_rewrites_bit_identically(tmp_path):
    """Read a canonical trial, synchronise it (nothing to change), write it again with what the
    reader kept: the source's own bytes, every chunk reused; a fresh compression of the same
    content (quaternions kept, no chunk reuse) gives those bytes too."""
    from mmcd_data.mcap.profile import SourceChunks
    from mmcd_data.recording.sync import SyncConfig

    src = tmp_path / "src.mcap"
    write_trial(general_trial(n_frames=5, n_points=30_000), src)
    chunks = SourceChunks()
    trial = _synchronised(src, SyncConfig(max_points=None), chunks)
    write_trial(trial, tmp_path / "again.mcap", reuse=chunks)
    write_trial(trial, tmp_path / "fresh.mcap", reuse=_quaternions_only(chunks))
    assert len(chunks) > 1
    assert (
        (tmp_path / "again.mcap").read_bytes()
        == src.read_bytes()
        == (tmp_path / "fresh.mcap").read_bytes()
    )
    # without the source's quaternions the /tf payloads re-round in the last bits
    write_trial(trial, tmp_path / "plain.mcap")
    assert (
        _messages_by_topic(tmp_path / "plain.mcap")[schema.TOPIC_TF]
        != _messages_by_topic(src)[schema.TOPIC_TF]
    )


def test_any_sync_change_gives_a_freshly_compressed_chunk(tmp_path, monkeypatch):
    """LiDAR downsampled / a narrower comm range: the content differs, so the changed chunks are
    compressed anew and the file equals a write without chunk reuse (and not the source)."""
    from mmcd_data.mcap.profile import SourceChunks
    from mmcd_data.mcap.writer import ProfileWriter
    from mmcd_data.recording.sync import SyncConfig

    src = tmp_path / "src.mcap"
    write_trial(general_trial(n_frames=5, n_points=30_000), src)
    for sync in (SyncConfig(max_points=1000), SyncConfig(max_points=None, comm_range_m=1.0)):
        chunks = SourceChunks()
        trial = _synchronised(src, sync, chunks)
        reused, real_finish = [], ProfileWriter._finish_chunk

        def counting(self, real_finish=real_finish, reused=reused):
            real_finish(self)
            reused.append(self.chunks_reused)

        monkeypatch.setattr(ProfileWriter, "_finish_chunk", counting)
        write_trial(trial, tmp_path / "changed.mcap", reuse=chunks)
        monkeypatch.undo()
        write_trial(trial, tmp_path / "fresh.mcap", reuse=_quaternions_only(chunks))
        assert (tmp_path / "changed.mcap").read_bytes() == (tmp_path / "fresh.mcap").read_bytes()
        assert (tmp_path / "changed.mcap").read_bytes() != src.read_bytes()
        assert max(reused) < len(chunks)


def test_source_chunk_is_reused_only_for_equal_content():
    from mcap.records import Chunk

    from mmcd_data.mcap.profile import SourceChunks

    chunks = SourceChunks()
    chunk = Chunk(
        compression="zstd",
        data=b"z",
        message_start_time=0,
        message_end_time=0,
        uncompressed_crc=1,
        uncompressed_size=4,
    )
    chunks.add(chunk, b"abcd")
    assert chunks.find(b"abcd") is chunk
    assert chunks.find(b"abce") is None and chunks.find(b"abc") is None


def _messages_by_topic(path):
    out = {}
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(log_time_order=False):
            out.setdefault(channel.topic, []).append(message.data)
    return out


def test_ground_truth_actors_round_trip_and_draw_as_a_scene(tmp_path):
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

    trial = general_trial(n_frames=2)
    for i, f in enumerate(trial.frames):
        f.actors = {
            "hazard": 7,
            "actors": [
                {
                    "id": 0,
                    "class": "car",
                    "center": [1.0 * i, 0.0, 0.8],
                    "size": [4.5, 1.9, 1.6],
                    "yaw": 0.1,
                    "velocity": [5.0, 0.0, 0.0],
                },
                {
                    "id": 7,
                    "class": "van",
                    "center": [20.0, 3.5, 1.1],
                    "size": [5.2, 2.1, 2.3],
                    "yaw": -3.0,
                    "velocity": [-8.0, 0.0, 0.0],
                },
            ],
        }
    path = tmp_path / "t.mcap"
    write_trial(trial, path)
    rec = read_recording(path)
    assert [s.value for s in rec.actors] == [f.actors for f in trial.frames]
    with open(path, "rb") as fh:
        scenes = [
            SceneUpdate.FromString(m.data)
            for _, ch, m in make_reader(fh).iter_messages(topics=[schema.TOPIC_SCENE])
        ]
    assert len(scenes) == 2
    (entity,) = scenes[1].entities
    assert entity.frame_id == schema.FRAME_WORLD and len(entity.cubes) == 2
    hazard = entity.cubes[1]
    assert (hazard.pose.position.x, hazard.size.z) == (20.0, pytest.approx(2.3))
    assert hazard.color.r == 1.0 and entity.cubes[0].color.r < 1.0
    assert 2 * np.arctan2(hazard.pose.orientation.z, hazard.pose.orientation.w) == pytest.approx(
        -3.0
    )
    assert "hazard 7" in entity.texts[0].text
    assert check_mcap(path) == []
