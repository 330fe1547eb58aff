"""A bag that is a FIFO or a device is refused at once (the bag reader blocked on it forever)."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

from pnpgap_infer.errors import ScanFormatError
from pnpgap_infer.io import iter_bag_messages, pointcloud_topics

pytestmark = pytest.mark.skipif(sys.platform == "win32", reason="FIFOs and /dev/zero are POSIX")
pytest.importorskip("rosbags")


def test_a_fifo_bag_or_dev_zero_is_refused_without_blocking(tmp_path: Path) -> None:
    fifo = tmp_path / "drive.bag"
    os.mkfifo(fifo)  # nobody writes it: opening it for reading would block forever
    zero = tmp_path / "zero.mcap"
    zero.symlink_to("/dev/zero")
    for bag in (fifo, zero):
        with pytest.raises(ScanFormatError, match=f"{bag.name}: expected a bag file, found a"):
            pointcloud_topics(bag)
        with pytest.raises(ScanFormatError, match=f"{bag.name}: expected a bag file"):
            next(iter(iter_bag_messages(bag)))


def test_a_ros2_folder_holding_a_fifo_is_refused(tmp_path: Path) -> None:
    folder = tmp_path / "drive"
    folder.mkdir()
    (folder / "metadata.yaml").write_text("rosbag2_bagfile_information: {}\n")
    os.mkfifo(folder / "drive_0.db3")
    with pytest.raises(ScanFormatError, match=r"drive_0\.db3: expected a bag file"):
        pointcloud_topics(folder)
