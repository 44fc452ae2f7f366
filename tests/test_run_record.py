"""A run's record (run.json) read back from any bytes: a run record, or `RunRecordError`."""

from __future__ import annotations

import json

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ballpit.log.runs import RunRecordError, read_run_json

JSON = st.recursive(st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(max_size=5),
                    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=8), inner, max_size=3),
                    max_leaves=10)
RECORDS = st.fixed_dictionaries({"config": st.dictionaries(st.text(max_size=8), JSON, max_size=3),
                                 "episodes": st.lists(st.dictionaries(st.text(max_size=8), JSON, max_size=3), max_size=3)})


def _is_record(value: object) -> bool:
    return (isinstance(value, dict) and isinstance(value.get("config"), dict) and isinstance(value.get("episodes"), list)
            and all(isinstance(e, dict) for e in value["episodes"]))


@settings(max_examples=150, deadline=None)
@given(value=JSON | RECORDS | st.dictionaries(st.sampled_from(["config", "episodes", "whatif"]), JSON, max_size=3))
def test_a_json_value_is_read_as_a_record_exactly_when_it_has_a_run_records_shape(tmp_path_factory, value):
    path = tmp_path_factory.mktemp("run") / "run.json"
    path.write_text(json.dumps(value))
    if _is_record(value):
        assert read_run_json(path) == value
    else:
        with pytest.raises(RunRecordError, match=r"^is not a run record \("):
            read_run_json(path)


@settings(max_examples=150, deadline=None)
@given(data=st.binary(max_size=200))
def test_any_bytes_are_a_record_or_a_run_record_error(tmp_path_factory, data):
    path = tmp_path_factory.mktemp("run") / "run.json"
    path.write_bytes(data)
    try:
        record = read_run_json(path)
    except RunRecordError as err:
        assert str(err).startswith(("is unreadable (", "is not a run record ("))
    else:
        assert _is_record(record)


def test_a_cut_run_json_is_unreadable_and_a_missing_one_is_not_found(tmp_path):
    path = tmp_path / "run.json"
    path.write_text(json.dumps({"config": {"world": {}}, "episodes": [{"episode_id": "a"}]})[:-7])
    with pytest.raises(RunRecordError, match=r"^is unreadable \("):
        read_run_json(path)
    with pytest.raises(FileNotFoundError):
        read_run_json(tmp_path / "none" / "run.json")
