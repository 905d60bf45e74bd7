"""Byte-reproducible shards, the safe reader, and the manifest (docs/data-contract.md §3.2,
docs/reliability.md §3)."""

import hashlib
import io
import json
import pickle
import tarfile

import numpy as np
import pytest
import webdataset as wds
from support.synthetic_trial import make_trial

from mmcd_data import schema
from mmcd_data.dataset.manifest import read_manifest, write_manifest
from mmcd_data.dataset.samples import decode_npy, trial_samples
from mmcd_data.dataset.shards import (
    check_member_name,
    encode_sample,
    iter_shard,
    member_name_problem,
    shard_entries,
    shard_plan,
    write_shards,
)
from mmcd_data.errors import DataError


def samples(n=5, agents=("ego", "cav1")):
    return list(trial_samples(make_trial(n_frames=n, agents=agents, hazard=True)))


def test_sample_members_and_meta():
    trial = make_trial(n_frames=2, agents=("ego", "cav1"), hazard=True)
    s = next(trial_samples(trial))
    assert s["__key__"] == "overtaking-0000_000000"
    assert set(s) == {
        "__key__",
        "ego.rgb.jpg",
        "ego.lidar.npy",
        "cav1.rgb.jpg",
        "cav1.lidar.npy",
        "meta.json",
        "brake.cls",
    }
    assert np.array_equal(decode_npy(s["ego.lidar.npy"]), trial.frames[0].agents["ego"].lidar)
    meta = json.loads(s["meta.json"])
    assert (
        meta["trial_id"] == "overtaking-0000"
        and meta["frame"] == 0
        and meta["scenario"] == "overtaking"
    )
    assert meta["agents"]["cav1"]["distance_m"] == pytest.approx(10.0)
    assert np.array_equal(
        np.array(meta["agents"]["cav1"]["pose"]), trial.frames[0].agents["cav1"].pose
    )
    assert np.array(meta["agents"]["ego"]["lidar_mount"]).shape == (4, 4)
    assert meta["hazard"]["actor"] == 7
    assert list(json.loads(s["meta.json"])) == sorted(meta)
    assert s["brake.cls"] == b"0" and next(iter(trial_samples(trial)))["brake.cls"] == b"0"
    assert list(trial_samples(trial))[1]["brake.cls"] == b"1"


def test_shards_byte_reproducible_and_readable_by_webdataset(tmp_path):
    a = write_shards(samples(), tmp_path / "a", "overtaking", 2)
    b = write_shards(samples(), tmp_path / "b", "overtaking", 2)
    assert [s.name for s in a] == [
        "overtaking-00000.tar",
        "overtaking-00001.tar",
        "overtaking-00002.tar",
    ]
    for sa, sb in zip(a, b):
        da, db = (tmp_path / "a" / sa.name).read_bytes(), (tmp_path / "b" / sb.name).read_bytes()
        assert da == db and hashlib.sha256(da).hexdigest() == sa.sha256 and len(da) == sa.size
    with tarfile.open(tmp_path / "a" / a[0].name) as tar:
        infos = tar.getmembers()
        assert {(i.mtime, i.uid, i.gid, i.uname, i.gname) for i in infos} == {
            (schema.SHARD_MTIME, 0, 0, "", "")
        }
        names = [i.name for i in infos]
        first = [n for n in names if n.startswith("overtaking-0000_000000.")]
        assert first == sorted(first)
        assert infos[0].offset == a[0].samples[0].offset == 0
        assert (
            next(i.offset for i in infos if i.name.startswith("overtaking-0000_000001."))
            == a[0].samples[1].offset
        )
    urls = [str(tmp_path / "a" / s.name) for s in a]
    got = list(wds.WebDataset(urls, shardshuffle=False))
    assert [g["__key__"] for g in got] == [s["__key__"] for s in samples()]
    assert got[3]["cav1.lidar.npy"] == samples()[3]["cav1.lidar.npy"]


def test_iter_shard_round_trip_and_entries(tmp_path):
    info = write_shards(samples(3), tmp_path, "x", 10)[0]
    back = list(iter_shard(tmp_path / info.name))
    assert back == samples(3)
    assert shard_entries(tmp_path / info.name) == info.samples


def test_write_shards_refuses_out_of_order(tmp_path):
    with pytest.raises(ValueError, match="out of key order"):
        write_shards(list(reversed(samples(2))), tmp_path, "x", 10)


@pytest.mark.parametrize(
    "name, problem",
    [
        ("/etc/overtaking-0000_000000.meta.json", "absolute path"),
        ("../overtaking-0000_000000.meta.json", "'..'"),
        ("a/../overtaking-0000_000000.meta.json", "'..'"),
        ("overtaking-0000_000000.meta json", "characters"),
        ("overtaking-0000_000000.ego.lidar.pkl", "pickle"),
        ("overtaking-0000.meta.json", "sample key"),
        ("overtaking-0000_000000.ego.depth.png", "data contract"),
        ("overtaking-0000_000000.notes.txt", "data contract"),
    ],
)
def test_member_name_problems(name, problem):
    assert problem in member_name_problem(name)
    with pytest.raises(ValueError):
        check_member_name(name)


def test_good_member_names():
    for name in (
        "overtaking-0000_000000.meta.json",
        "left_turn-0001_000003.cav2.lidar.npy",
        "d/x_000001.uav1.rgb.jpg",
    ):
        assert member_name_problem(name) is None


def raw_tar(path, members):
    with tarfile.open(path, "w", format=tarfile.USTAR_FORMAT) as tar:
        for name, data in members:
            ti = tarfile.TarInfo(name)
            ti.size = len(data)
            tar.addfile(ti, io.BytesIO(data))


@pytest.mark.parametrize(
    "name", ["../overtaking-0000_000000.meta.json", "/overtaking-0000_000000.meta.json"]
)
def test_iter_shard_refuses_unsafe_names(tmp_path, name):
    raw_tar(tmp_path / "bad.tar", [("overtaking-0000_000000.brake.cls", b"0"), (name, b"{}")])
    with pytest.raises(DataError, match="absolute path|'..'") as e:
        list(iter_shard(tmp_path / "bad.tar"))
    assert e.value.path.endswith("bad.tar")


def test_iter_shard_refuses_pickle_in_npy_member(tmp_path):
    payload = pickle.dumps(np.zeros((3, 4), np.float32))
    raw_tar(tmp_path / "p.tar", [("overtaking-0000_000000.ego.lidar.npy", payload)])
    with pytest.raises(DataError, match="not an .npy"):
        list(iter_shard(tmp_path / "p.tar"))
    buf = io.BytesIO()
    np.save(buf, np.array([{"a": 1}], dtype=object))  # np.save pickles object arrays
    raw_tar(tmp_path / "o.tar", [("overtaking-0000_000000.ego.lidar.npy", buf.getvalue())])
    with pytest.raises(DataError, match="Python objects"):
        list(iter_shard(tmp_path / "o.tar"))


def test_iter_shard_refuses_links_and_repeats(tmp_path):
    with tarfile.open(tmp_path / "l.tar", "w") as tar:
        ti = tarfile.TarInfo("overtaking-0000_000000.meta.json")
        ti.type, ti.linkname = tarfile.SYMTYPE, "/etc/passwd"
        tar.addfile(ti)
    with pytest.raises(DataError, match="not a regular file"):
        list(iter_shard(tmp_path / "l.tar"))
    raw_tar(
        tmp_path / "r.tar",
        [("k_000000.brake.cls", b"0"), ("k_000001.brake.cls", b"0"), ("k_000000.meta.json", b"{}")],
    )
    with pytest.raises(DataError, match="appears twice"):
        list(iter_shard(tmp_path / "r.tar"))


def test_truncated_shard_is_a_data_error(tmp_path):
    info = write_shards(samples(2), tmp_path, "x", 10)[0]
    path = tmp_path / info.name
    path.write_bytes(path.read_bytes()[:700])
    with pytest.raises(DataError):
        list(iter_shard(path))


def test_shard_plan_gives_every_worker_a_shard():
    assert shard_plan(1000, 100, 8) == 100
    assert shard_plan(100, 100, 8) == 12  # ceil(100/12) = 9 shards ≥ 8
    assert shard_plan(5, 100, 8) == 1
    for n in range(1, 300):
        per = shard_plan(n, 64, 8)
        assert -(-n // per) >= min(n, 8) and per <= 64


def test_encode_sample_sizes():
    enc = encode_sample(samples(1)[0])
    assert len(enc.blob) % 512 == 0 and set(enc.sizes) == set(samples(1)[0]) - {"__key__"}


def test_manifest_round_trip_deterministic(tmp_path):
    rows = [
        {
            "key": f"t-0000_{i:06d}",
            "trial_id": "t-0000",
            "scenario": "t",
            "frame": i,
            "t_ns": i * 10,
            "brake": i % 2,
            "agents": ["cav1", "ego"],
            "modalities": ["rgb", "lidar"],
            "shard": "shards/t-00000.tar",
            "offset": 512 * i,
            "sizes": {"meta.json": 10, "brake.cls": 1},
            "sha256": "ab" * 32,
        }
        for i in range(3)
    ]
    write_manifest(list(reversed(rows)), tmp_path / "a.parquet")
    write_manifest(rows, tmp_path / "b.parquet")
    assert (tmp_path / "a.parquet").read_bytes() == (tmp_path / "b.parquet").read_bytes()
    back = read_manifest(tmp_path / "a.parquet")
    assert [r["key"] for r in back] == [r["key"] for r in rows]
    assert back[0]["agents"] == ["ego", "cav1"] and back[0]["modalities"] == ["lidar", "rgb"]
    assert back[1]["sizes"] == {"brake.cls": 1, "meta.json": 10}
    with pytest.raises(ValueError, match="repeat"):
        write_manifest(rows + rows[:1], tmp_path / "c.parquet")


@pytest.mark.parametrize(
    "name, size",
    [
        ("overtaking-0000_000001.ego.rgb.jpg", 12345),
        ("x_000000.meta.json", 0),
        ("k_000000." + "a" * 91, 8**11 - 1),
        ("d/" * 60 + "k_000000.meta.json", 7),
    ],
)
def test_packed_tar_header_equals_tarfile(name, size):
    from mmcd_data.dataset.shards import _tarfile_header, tar_header

    assert tar_header(name, size) == _tarfile_header(name, size)


def test_card_with_splits_counts_rows_per_split(tmp_path):
    import yaml

    from mmcd_data.dataset.card import write_card

    def row(i, side):
        return {
            "key": f"t-{i:04d}_000000",
            "trial_id": f"t-{i:04d}",
            "scenario": "t",
            "frame": 0,
            "t_ns": 0,
            "brake": i % 2,
            "agents": ["ego"],
            "modalities": ["rgb"],
            "shard": f"{side}/t-00000.tar",
            "offset": 0,
            "sizes": {"ego.rgb.jpg": 100, "meta.json": 10, "brake.cls": 1},
            "sha256": "0" * 64,
        }

    rows = [row(0, "train"), row(1, "train"), row(2, "test")]
    text = write_card(
        tmp_path,
        rows,
        "case A",
        {"case": "A", "seed": 3},
        splits={"train": ["train/*.tar"], "test": ["test/*.tar"]},
    )
    front = yaml.safe_load(text.split("---\n")[1])
    assert [
        (s["name"], s["num_examples"], s["num_bytes"]) for s in front["dataset_info"]["splits"]
    ] == [("train", 2, 222), ("test", 1, 111)]
    assert front["configs"][0]["data_files"] == [
        {"split": "train", "path": ["train/*.tar"]},
        {"split": "test", "path": ["test/*.tar"]},
    ]
    assert "- `train`: 2 trials, 2 frames, brake share 50.0 %" in text and "| `seed` | 3 |" in text
    assert (tmp_path / "README.md").read_text() == text


def test_meta_json_turns_non_finite_values_into_null():
    from mmcd_data.dataset.samples import encode_json

    assert json.loads(
        encode_json({"ttc": float("inf"), "v": np.array([1.5, np.nan]), "n": np.int64(3)})
    ) == {"ttc": None, "v": [1.5, None], "n": 3}


def test_the_npy_encoder_is_format_1_0_in_c_order_whatever_the_layout():
    from mmcd_data.dataset.samples import encode_array, encode_depth_npy, encode_npy

    a = np.arange(24, dtype="<f4").reshape(4, 6)
    buf = io.BytesIO()
    np.save(buf, a, allow_pickle=False)
    assert encode_array(a) == buf.getvalue()  # the bytes np.save gives a C-ordered array
    assert encode_array(a).startswith(b"\x93NUMPY\x01\x00")
    assert encode_array(np.asfortranarray(a)) == encode_array(a)  # layout does not leak in
    assert encode_array(a[:, ::2]) == encode_array(a[:, ::2].copy())
    assert encode_npy(a.astype(np.float64)[:, :4]) == encode_array(a[:, :4])
    assert decode_npy(encode_depth_npy(np.full((2, 3), 7))).dtype == schema.DEPTH_DTYPE
