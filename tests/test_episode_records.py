"""The episode record's one owner: constructor, schema check, reader and writer."""

from __future__ import annotations

from pathlib import Path

import pytest

from comani.episode_records import (
    ALWAYS_WRITTEN,
    PROVENANCE_KEYS,
    STATUS_KEYS,
    EpisodeRecord,
    RecordError,
    RecordsCorruptError,
    read_record_lines,
    record_line,
    write_records,
)
from comani.tasks import PaperIndex, Suite, get_task

MOD_0 = get_task(Suite.MOD, PaperIndex(Suite.MOD, 0))


def test_optional_groups_follow_the_fixed_keys_in_order() -> None:
    plain = EpisodeRecord.for_task(MOD_0, 2, policy="p", result={"success": True})
    assert list(plain.to_dict()) == list(ALWAYS_WRITTEN)
    full = EpisodeRecord.for_task(MOD_0, 2, policy="p", result=None, training_data="none",
                                  status="error", error="lost", error_type="ServerLost",
                                  extra={"note": 1})
    assert list(full.to_dict()) == [*ALWAYS_WRITTEN, *PROVENANCE_KEYS, *STATUS_KEYS, "note"]
    assert full.is_error and not plain.is_error
    assert (plain.suite, plain.paper_index, plain.code_id, plain.split) == ("mod", 0, 1, "id")


def test_an_error_record_needs_no_result_and_an_old_record_is_schema_1() -> None:
    raw = {"suite": "mod", "paper_index": 0, "code_id": 1, "instruction": "x", "init_index": 0,
           "switch": "es", "policy": "p", "variant": None, "status": "error", "error": "lost"}
    record = EpisodeRecord.from_dict(raw, "f:1")
    assert record.is_error and record.result is None and record.schema == 1
    with pytest.raises(RecordError, match=r"f:1: the record lacks required key.*result"):
        EpisodeRecord.from_dict({k: v for k, v in raw.items() if k != "status"}, "f:1")
    with pytest.raises(RecordError, match="f:1: the record must be a JSON object"):
        EpisodeRecord.from_dict([1, 2], "f:1")


def test_only_an_unterminated_last_line_is_forgiven(tmp_path: Path) -> None:
    path = write_records(tmp_path / "episodes.jsonl",
                         [EpisodeRecord.for_task(MOD_0, i, policy="p", result={})
                          for i in range(2)])
    good = path.read_text()
    cut_off: list[str] = []
    path.write_text(good + record_line(EpisodeRecord.for_task(MOD_0, 9, policy="p",
                                                              result={}))[:30])
    numbers = [n for n, _ in read_record_lines(path, on_cut_off=lambda w, e: cut_off.append(w))]
    assert numbers == [1, 2] and cut_off == [f"{path}:3"]
    path.write_text(good + '{"suite": "mo\n')  # terminated: not what a crash leaves
    with pytest.raises(RecordsCorruptError, match=r"episodes.jsonl:3: not valid JSON"):
        read_record_lines(path)


def test_the_writer_writes_strict_json(tmp_path: Path) -> None:
    record = EpisodeRecord.for_task(MOD_0, 0, policy="p", result={"progress": float("nan")})
    assert '"progress": null' in record_line(record)
    assert read_record_lines(tmp_path / "missing.jsonl") == []
