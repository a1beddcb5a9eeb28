"""Bags without ROS: writing, metadata in rosbag2 Jazzy form, info, reindex after a crash."""

import shutil
from pathlib import Path

import pytest
import yaml
from helpers_bags import CLOCK, clock_bytes, offered_qos

from mstrack_world.bag import (
    BagError,
    BagWriter,
    TopicSpec,
    bag_info,
    format_info,
    read_messages,
    reindex,
    type_hash,
)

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


def test_existing_bag_folder_is_refused_and_kept(tmp_path):
    _write(tmp_path / "bag", 2)
    before = (tmp_path / "bag" / "bag.mcap").read_bytes()
    with pytest.raises(BagError, match="exists already"):
        BagWriter(tmp_path / "bag")
    assert (tmp_path / "bag" / "bag.mcap").read_bytes() == before


def test_unwritable_place_is_refused(tmp_path):
    (tmp_path / "file").write_text("not a folder")
    with pytest.raises(BagError, match="cannot create"):
        BagWriter(tmp_path / "file" / "bag")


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
