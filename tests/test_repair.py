"""`craterhaul review LOG --repair OUT.mcap` (issue 17): a crashed log's finalized, indexed copy, which mcap's
default reader opens, with every message up to the break."""

from __future__ import annotations

import collections
import struct
from pathlib import Path

import pytest
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, make_reader

from craterhaul.app.cli import main
from ground.repair import REPAIR_METADATA, repair_log


@pytest.fixture(scope="module")
def real_log(short_climb_runs) -> Path:
    """run.mcap of a real, short SIL (the climb up ended by a 12 s time limit: the session's shared run)."""
    run = short_climb_runs(0)
    assert run.result.returncode == 1, run.result.stdout + run.result.stderr  # the time limit ends it
    return run.mcap


def _default_reader(path: Path) -> list[tuple[str, int, bytes]]:
    """Every message as mcap's default reader gives it (seeking, by the index, in log-time order)."""
    with open(path, "rb") as stream:
        return [(channel.topic, message.log_time, message.data)
                for _, channel, message in make_reader(stream).iter_messages()]


def _to_the_break(path: Path) -> list[tuple[str, int, bytes]]:
    """What the non-seeking reader yields in file order before it raises at the break."""
    got = []
    with open(path, "rb") as stream:
        try:
            for _, channel, message in NonSeekingReader(stream).iter_messages(log_time_order=False):
                got.append((channel.topic, message.log_time, message.data))
        except (McapError, EOFError, ValueError, struct.error):  # EndOfFile, or struct.error in the summary
            pass
    return got


def _cut(source: Path, target: Path, size: int) -> Path:
    target.write_bytes(source.read_bytes()[:size])
    return target


def test_a_whole_log_cannot_be_read_by_the_default_reader_once_cut(real_log, tmp_path):
    cut = _cut(real_log, tmp_path / "cut.mcap", real_log.stat().st_size // 2)
    with open(cut, "rb") as stream, pytest.raises(McapError):
        list(make_reader(stream).iter_messages())


def _cut_point(log: Path, where: str) -> int:
    """A byte offset of the whole log: inside its second chunk, at a chunk boundary, inside the last chunk,
    inside the summary section, one byte short of the end."""
    with open(log, "rb") as stream:
        reader = make_reader(stream)
        summary = reader.get_summary()
    data = log.read_bytes()
    footer_at = len(data) - 8 - 29  # the footer record (opcode, length, summary start, ...) before the magic
    summary_start = int.from_bytes(data[footer_at + 9:footer_at + 17], "little")
    chunks = sorted(summary.chunk_indexes, key=lambda index: index.chunk_start_offset)
    assert len(chunks) >= 4
    middle = chunks[len(chunks) // 2]
    points = {"second chunk": chunks[1].chunk_start_offset + chunks[1].chunk_length // 2,
              "chunk boundary": middle.chunk_start_offset,
              "last chunk": chunks[-1].chunk_start_offset + chunks[-1].chunk_length // 3,
              "summary": summary_start + 10,
              "last byte": log.stat().st_size - 1}
    return points[where]


@pytest.mark.parametrize("where", ["second chunk", "chunk boundary", "last chunk", "summary", "last byte"])
def test_a_cut_log_repaired_is_read_by_make_reader_with_every_message_up_to_the_break(real_log, tmp_path, where):
    whole = collections.Counter(_default_reader(real_log))
    cut = _cut(real_log, tmp_path / "cut.mcap", _cut_point(real_log, where))
    report = repair_log(cut, tmp_path / "repaired.mcap")
    repaired = _default_reader(tmp_path / "repaired.mcap")
    assert len(repaired) == report.saved > 0
    kept = collections.Counter(repaired)
    assert not kept - whole  # nothing made up: every message is one of the whole log's
    assert not collections.Counter(_to_the_break(cut)) - kept  # nothing lost that the break left readable
    assert not report.state.complete and "broke at byte" in report.where_it_broke()
    with open(tmp_path / "repaired.mcap", "rb") as stream:
        reader = make_reader(stream)
        summary = reader.get_summary()
        assert summary is not None and summary.chunk_indexes  # finalized and indexed
        (metadata,) = [m for m in reader.iter_metadata() if m.name == REPAIR_METADATA]
        assert metadata.metadata["messages_saved"] == str(report.saved)


def test_a_flipped_byte_loses_one_chunk_and_the_rest_is_kept(real_log, tmp_path):
    data = bytearray(real_log.read_bytes())
    # In the middle of the chunk nearest the log's middle: the log's own middle byte fell in a message index
    # between two chunks for about one log in seven, and nothing was lost.
    with open(real_log, "rb") as stream:
        chunks = make_reader(stream).get_summary().chunk_indexes
    chunk = min(chunks, key=lambda index: abs(index.chunk_start_offset - len(data) // 2))
    middle = chunk.chunk_start_offset + chunk.chunk_length // 2
    data[middle] ^= 0xFF
    damaged = tmp_path / "flipped.mcap"
    damaged.write_bytes(bytes(data))
    whole = _default_reader(real_log)
    report = repair_log(damaged, tmp_path / "repaired.mcap")
    repaired = _default_reader(tmp_path / "repaired.mcap")
    assert not collections.Counter(repaired) - collections.Counter(whole)
    (skip,) = report.state.skipped
    assert skip.start_byte <= middle < skip.end_byte
    assert len(repaired) == len(whole) - skip.messages  # only the damaged chunk's messages are gone
    assert "skipped" in report.where_it_broke()
    # The ground's summary, written last, is still there.
    assert any(topic == "ground/summary" for topic, _, _ in repaired)


def test_a_channel_whose_record_was_lost_keeps_its_messages_under_a_stand_in_topic(real_log, tmp_path):
    # Damage the first chunk (it announces most channels) and cut the file, so no summary can tell them.
    data = bytearray(real_log.read_bytes())
    data[200] ^= 0xFF
    damaged = tmp_path / "damaged.mcap"
    damaged.write_bytes(bytes(data[: len(data) // 2]))
    report = repair_log(damaged, tmp_path / "repaired.mcap")
    assert report.lost_channels
    topics = {topic for topic, _, _ in _default_reader(tmp_path / "repaired.mcap")}
    assert any("its record was lost" in topic for topic in topics)


def test_the_command_line_says_what_was_saved_and_where_the_log_broke(real_log, tmp_path, capsys):
    cut = _cut(real_log, tmp_path / "cut.mcap", real_log.stat().st_size // 3)
    out = tmp_path / "repaired.mcap"
    assert main(["review", str(cut), "--repair", str(out)]) == 0
    printed = capsys.readouterr().out
    saved = len(_default_reader(out))
    assert f"saved {saved} messages" in printed and "broke at byte" in printed


def _error(argv: list[str], capsys) -> str:
    assert main(argv) == 2
    captured = capsys.readouterr()
    assert "Traceback" not in captured.err and len(captured.err.strip().splitlines()) == 1
    return captured.err


def test_bad_input_is_one_line_exit_2_and_nothing_is_overwritten(real_log, tmp_path, capsys):
    cut = _cut(real_log, tmp_path / "cut.mcap", real_log.stat().st_size // 2)
    before = cut.read_bytes()
    assert "the log itself" in _error(["review", str(cut), "--repair", str(cut)], capsys)
    existing = tmp_path / "existing.mcap"
    existing.write_bytes(b"keep me")
    assert "--overwrite" in _error(["review", str(cut), "--repair", str(existing)], capsys)
    assert existing.read_bytes() == b"keep me"
    assert "is a directory" in _error(["review", str(cut), "--repair", str(tmp_path)], capsys)
    assert "does not exist" in _error(["review", str(cut), "--repair", str(tmp_path / "no" / "x.mcap")], capsys)
    assert "not an MCAP file" in _error(["review", str(existing), "--repair", str(tmp_path / "y.mcap")], capsys)
    assert "no message could be read" in _error(
        ["review", str(_cut(real_log, tmp_path / "tiny.mcap", 40)), "--repair", str(tmp_path / "z.mcap")], capsys)
    assert "--out" in _error(["review", str(cut), "--repair", str(tmp_path / "w.mcap"), "--out", "d"], capsys)
    assert "only with --repair" in _error(["review", str(cut), "--overwrite"], capsys)
    assert cut.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cut.mcap", "existing.mcap", "tiny.mcap"]
    # With the flag, an existing file is replaced by the copy.
    assert main(["review", str(cut), "--repair", str(existing), "--overwrite"]) == 0
    assert _default_reader(existing)
