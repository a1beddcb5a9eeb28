"""Bags without ROS: writing, metadata in rosbag2 Jazzy form, info, reindex after a crash."""

import os
import shutil
import struct
from pathlib import Path

import pytest
import yaml
from helpers_bags import CLOCK, clock_bytes, offered_qos
from rosbags.rosbag2 import Writer

from mstrack_world.bag import (
    MCAP_MAGIC,
    BagError,
    BagWriter,
    TopicSpec,
    bag_info,
    check_new_bag_dir,
    format_info,
    read_messages,
    reindex,
    type_hash,
)
from mstrack_world.cli import main

OFFERED = offered_qos()


def _write(path: Path, count: int, close: bool = True) -> BagWriter:
    bag = BagWriter(path, checkpoint_period_s=1e9)
    bag.add_topic(TopicSpec("/clock", CLOCK, type_hash(CLOCK), (OFFERED,)))
    for k in range(count):
        bag.write("/clock", 1_000_000_000 * (k + 1), clock_bytes(k))
    if close:
        bag.close()
    return bag


def test_bag_metadata_is_rosbag2_jazzy(tmp_path):
    _write(tmp_path / "bag", 5)
    meta = yaml.safe_load((tmp_path / "bag" / "metadata.yaml").read_text())
    info = meta["rosbag2_bagfile_information"]
    assert info["version"] == 9
    assert info["storage_identifier"] == "mcap"
    assert info["ros_distro"] == "jazzy"
    assert info["message_count"] == 5
    assert info["relative_file_paths"] == ["bag.mcap"]
    topic = info["topics_with_message_count"][0]
    assert topic["message_count"] == 5
    tm = topic["topic_metadata"]
    assert tm["name"] == "/clock" and tm["type"] == CLOCK and tm["serialization_format"] == "cdr"
    assert tm["type_description_hash"].startswith("RIHS01_")
    assert tm["offered_qos_profiles"][0]["reliability"] == "reliable"
    assert tm["offered_qos_profiles"][0]["deadline"] == {"sec": 9223372036, "nsec": 854775807}
    assert isinstance(info["custom_data"], dict)


def test_bag_info_and_messages(tmp_path):
    _write(tmp_path / "bag", 4)
    info = bag_info(tmp_path / "bag")
    assert info.message_count == 4
    assert info.duration_s == pytest.approx(3.0)
    assert [(t.name, t.count) for t in info.topics] == [("/clock", 4)]
    assert "/clock" in format_info(info)
    secs = [m.clock.sec for _, _, m in read_messages(tmp_path / "bag")]
    assert secs == [0, 1, 2, 3]


@pytest.mark.parametrize("below", ["bag", "sub/bag"])
def test_a_bag_folder_under_a_file_is_refused_naming_the_file(below, tmp_path):
    """`record -o FILE/bag` said "cannot create FILE (File exists)", mkdir's words."""
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(BagError, match=r"notes\.txt is a file, so .* cannot be made"):
        check_new_bag_dir(tmp_path / "notes.txt" / below)
    assert (tmp_path / "notes.txt").read_text() == "mine"


def test_existing_bag_folder_is_refused_and_kept(tmp_path):
    _write(tmp_path / "bag", 2)
    before = (tmp_path / "bag" / "bag.mcap").read_bytes()
    with pytest.raises(BagError, match="exists already"):
        BagWriter(tmp_path / "bag")
    assert (tmp_path / "bag" / "bag.mcap").read_bytes() == before


def test_unknown_type_is_refused(tmp_path):
    bag = BagWriter(tmp_path / "bag")
    with pytest.raises(BagError, match="not a ROS 2 Jazzy type"):
        bag.add_topic(TopicSpec("/x", "nope_msgs/msg/Nope"))
    bag.close()


def test_reindex_recovers_checkpointed_messages_of_a_killed_writer(tmp_path):
    bag = _write(tmp_path / "live", 10, close=False)
    bag.checkpoint()  # 10 messages are in the file now
    bag.write("/clock", 99_000_000_000, clock_bytes(99))  # still in memory: lost
    crashed = tmp_path / "crashed"
    crashed.mkdir()
    data = (tmp_path / "live" / "live.mcap").read_bytes()
    (crashed / "crashed.mcap").write_bytes(data + b"\x06\x00\x01")  # a torn last record
    with pytest.raises(BagError, match="reindex"):
        bag_info(crashed)
    info = reindex(crashed)
    assert info.message_count == 10
    assert (crashed / "crashed.mcap.truncated").exists()  # the original is kept
    assert [m.clock.sec for _, _, m in read_messages(crashed)] == list(range(10))
    assert reindex(crashed).message_count == 10  # a complete bag is left as it is
    bag.close()
    shutil.rmtree(tmp_path / "live")


def test_reindex_of_a_folder_without_mcap(tmp_path):
    with pytest.raises(BagError, match="no .mcap"):
        reindex(tmp_path)


def _record(op: int, body: bytes) -> bytes:
    return struct.pack("<BQ", op, len(body)) + body


def _text(data: bytes) -> bytes:
    return struct.pack("<I", len(data)) + data


SCHEMA = _record(
    0x03, struct.pack("<H", 1) + _text(CLOCK.encode()) + _text(b"ros2msg") + _text(b"")
)


def _channel(schema_id: int, metadata: bytes = b"") -> bytes:
    body = struct.pack("<HH", 1, schema_id) + _text(b"/clock") + _text(b"cdr")
    return _record(0x04, body + struct.pack("<I", len(metadata)) + metadata)


def _chunk(records: bytes) -> bytes:
    return _record(0x06, bytes(28) + _text(b"") + struct.pack("<Q", len(records)) + records)


def _message(channel_id: int) -> bytes:
    return _record(0x05, struct.pack("<HIQQ", channel_id, 0, 1, 1) + clock_bytes(0))


@pytest.mark.parametrize(
    ("records", "reason"),
    [
        (_record(0x03, b"\x01"), "the schema record at byte 8 is malformed (shorter than"),
        (
            _record(0x03, struct.pack("<H", 1) + _text(b"\xff\xfe") + _text(b"") + _text(b"")),
            "the schema record at byte 8 is malformed (a string is not UTF-8)",
        ),
        (
            _record(0x03, struct.pack("<H", 1) + struct.pack("<I", 99)),
            "(a string of 99 bytes runs past the end of the record)",
        ),
        (_channel(7) + _message(1), "channel 1 ('/clock') names schema 7, which no earlier"),
        (
            SCHEMA + _channel(1) + _message(9),
            f"the message record at byte {8 + len(SCHEMA) + len(_channel(1))} is malformed "
            "(its channel 9 is defined by no earlier record)",
        ),
        (SCHEMA + _channel(1) + _record(0x05, b"\x01\x00"), "message record at byte"),
        (_record(0x06, bytes(28) + _text(b"") + struct.pack("<Q", 50)), "run past its end"),
        (_chunk(_chunk(b"")), "the chunk record at byte 57 is malformed (a chunk inside a chunk)"),
        (
            SCHEMA + _channel(1, _text(b"offered_qos_profiles") + _text(b"[1, [2")),
            f"the channel record at byte {8 + len(SCHEMA)} is malformed (channel 1: "
            "offered_qos_profiles is not a list of QoS profiles",
        ),
    ],
    ids=[
        "short",
        "not-utf8",
        "long-string",
        "no-schema",
        "no-channel",
        "short-msg",
        "chunk",
        "nested-chunk",
        "bad-qos",
    ],
)
def test_reindex_of_a_malformed_record_names_file_and_byte_and_changes_nothing(
    tmp_path, capsys, records, reason
):
    bag = tmp_path / "bag"
    bag.mkdir()
    (bag / "bag.mcap").write_bytes(MCAP_MAGIC + records)
    assert main(["bag", "reindex", str(bag)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"{bag / 'bag.mcap'}: " in err[0] and reason in err[0], err
    assert sorted(p.name for p in bag.iterdir()) == ["bag.mcap"]  # no .reindex/ left
    assert (bag / "bag.mcap").read_bytes() == MCAP_MAGIC + records


def _crashed_bag(tmp_path: Path) -> tuple[Path, bytes]:
    bag = tmp_path / "crashed"
    bag.mkdir()
    data = MCAP_MAGIC + SCHEMA + _channel(1) + _message(1) + b"\x05\x00"  # a torn last record
    (bag / "crashed.mcap").write_bytes(data)
    return bag, data


def test_reindex_failing_while_writing_leaves_the_bag_as_it_was(tmp_path, monkeypatch):
    bag, data = _crashed_bag(tmp_path)

    def full_disk(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(Writer, "write", full_disk)
    with pytest.raises(BagError, match=r"cannot write the reindexed bag .*No space left"):
        reindex(bag)
    assert sorted(p.name for p in bag.iterdir()) == ["crashed.mcap"]
    assert (bag / "crashed.mcap").read_bytes() == data


def test_reindex_failing_at_the_last_rename_puts_the_files_back(tmp_path, monkeypatch):
    bag, data = _crashed_bag(tmp_path)

    replace = os.replace

    def refused_for_the_bag(src, dst):
        if Path(dst) == bag / "metadata.yaml":
            raise OSError(13, "Permission denied")
        replace(src, dst)

    monkeypatch.setattr("mstrack_world.bag.os.replace", refused_for_the_bag)
    with pytest.raises(BagError, match="Permission denied"):
        reindex(bag)
    assert sorted(p.name for p in bag.iterdir()) == ["crashed.mcap"]
    assert (bag / "crashed.mcap").read_bytes() == data
    monkeypatch.undo()
    assert reindex(bag).message_count == 1


def test_reindex_does_not_overwrite_a_kept_original(tmp_path):
    bag, data = _crashed_bag(tmp_path)
    (bag / "crashed.mcap.truncated").write_bytes(b"an earlier original")
    with pytest.raises(BagError, match=r"crashed\.mcap\.truncated exists already"):
        reindex(bag)
    assert (bag / "crashed.mcap.truncated").read_bytes() == b"an earlier original"
    assert (bag / "crashed.mcap").read_bytes() == data
    assert not (bag / ".reindex").exists()


@pytest.mark.parametrize(
    "damage",
    [
        lambda bag: (bag / "bag.mcap").write_bytes((bag / "bag.mcap").read_bytes()[:-300]),
        lambda bag: (bag / "metadata.yaml").write_text(""),
    ],
    ids=["mcap-cut-short", "metadata-emptied"],
)
def test_a_damaged_bag_with_metadata_is_named_with_the_reindex_that_recovers_it(
    tmp_path, capsys, damage
):
    """`mstrack bag info` and `play` said only "cannot read the bag ...: File end magic is
    invalid." of a bag whose .mcap was cut short (a disk that filled, a copy that stopped),
    though `mstrack bag reindex` recovers it."""
    bag = tmp_path / "bag"
    _write(bag, 20)
    damage(bag)
    assert main(["bag", "info", str(bag)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"`mstrack bag reindex {bag}` recovers" in err[0], err
    assert main(["bag", "reindex", str(bag)]) == 0
    assert bag_info(bag).message_count > 0


def test_the_folder_of_a_run_given_as_a_bag_names_the_bag_inside(tmp_path, capsys):
    """`mstrack bag info runs/demo` (the run, not runs/demo/bag) said only "is not a bag: it
    has no metadata.yaml"."""
    _write(tmp_path / "bag", 3)
    assert main(["bag", "info", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert f"{tmp_path} is not a bag" in err and f"is {tmp_path / 'bag'}" in err


def test_bag_play_of_a_folder_that_is_no_bag_says_so_before_it_asks_for_a_domain(
    tmp_path, capsys, monkeypatch
):
    """`mstrack bag play /no/such/bag` without a domain was told to pass --domain-id."""
    monkeypatch.delenv("ROS_DOMAIN_ID", raising=False)
    assert main(["bag", "play", str(tmp_path / "none")]) == 2
    err = capsys.readouterr().err
    assert "is not a bag" in err and "domain" not in err
    _write(tmp_path / "bag", 2)
    assert main(["bag", "play", str(tmp_path / "bag")]) == 2  # a bag: now the domain
    assert "no domain: pass --domain-id N" in capsys.readouterr().err
