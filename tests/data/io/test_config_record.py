"""A `config.json` kind (mmcd_data/io/config_record.py): its one writer writes the bytes every JSON
of the project has, and its one reader refuses a bad file in one line naming the file and the key,
never falling back to defaults (docs/reliability.md §1)."""

from __future__ import annotations

import pytest

from mmcd_data import schema
from mmcd_data.errors import DataError
from mmcd_data.io.atomic import write_json
from mmcd_data.io.config_record import ConfigKind, DictOf

INNER = ConfigKind("inner table", {"width": int}, required=frozenset({"width"}))
KIND = ConfigKind(
    "test config",
    {"name": str, "rate": float, "count": int, "inner": INNER, "weights": DictOf(float)},
    required=frozenset({"name", "count"}),
    minimal=frozenset({"name"}),
)
GOOD = {"name": "a", "rate": 2, "count": 3, "inner": {"width": 4}, "weights": {"x": 0.5}}


def test_a_written_record_reads_back_with_the_bytes_of_the_one_json_writer(tmp_path):
    (tmp_path / "by-kind").mkdir()
    (tmp_path / "plain").mkdir()
    KIND.write(tmp_path / "by-kind", GOOD)
    write_json(tmp_path / "plain" / schema.RESOLVED_CONFIG, GOOD)
    written = (tmp_path / "by-kind" / schema.RESOLVED_CONFIG).read_bytes()
    assert written == (tmp_path / "plain" / schema.RESOLVED_CONFIG).read_bytes()
    assert KIND.read(tmp_path / "by-kind") == GOOD


def test_a_writer_may_not_write_a_record_that_breaks_its_kind(tmp_path):
    with pytest.raises(ValueError, match="test config not written: no 'count'"):
        KIND.write(tmp_path, {"name": "a"})  # a reader would take it (minimal), a writer not
    assert not (tmp_path / schema.RESOLVED_CONFIG).exists()


@pytest.mark.parametrize(
    "text, problem",
    [
        ("{not json", "not a JSON test config"),
        ("[1, 2]", "the file is a list, not an object"),
        ('{"rate": 1.0}', "no 'name' (test config)"),
        ('{"name": "a", "colour": 1}', "unknown key 'colour' (test config: count, inner, name"),
        ('{"name": "a", "count": true}', "'count' is true or false, not an integer"),
        ('{"name": "a", "inner": {"width": "4"}}', "'inner.width' is a string, not an integer"),
        ('{"name": "a", "weights": {"x": "heavy"}}', "'weights.x' is a string, not a number"),
    ],
)
def test_a_bad_file_is_refused_naming_the_file_and_the_key(tmp_path, text, problem):
    path = tmp_path / schema.RESOLVED_CONFIG
    path.write_text(text)
    with pytest.raises(DataError) as e:
        KIND.read(tmp_path)
    message = str(e.value)
    assert str(path) in message and problem in message and "\n" not in message


def test_a_reader_asks_for_what_it_needs_and_a_missing_file_only_when_allowed(tmp_path):
    assert KIND.read(tmp_path, missing_ok=True) is None
    with pytest.raises(DataError, match="unreadable test config"):
        KIND.read(tmp_path)
    (tmp_path / schema.RESOLVED_CONFIG).write_text('{"name": "a"}')
    assert KIND.read(tmp_path) == {"name": "a"}
    with pytest.raises(DataError, match="no 'rate'"):
        KIND.read(tmp_path, need=("rate",))
