"""Container readers: MCAP (our own record walk, with salvage), ROS 1 bags (rosbags, or a record
scan when the index is gone) and ROS 2 bags (rosbags).

Each yields batches of raw messages in file order and says what the container declares; see
:mod:`ingest.readers.base`.
"""

from __future__ import annotations

from preshape.ingest.readers.base import BATCH, Batch, Channel, LogReader, library_errors
from preshape.ingest.readers.mcap_reader import McapReader
from preshape.ingest.readers.rosbag_readers import Ros1Reader, Ros2Reader, ros2_metadata

__all__ = [
    "BATCH",
    "Batch",
    "Channel",
    "LogReader",
    "McapReader",
    "Ros1Reader",
    "Ros2Reader",
    "library_errors",
    "ros2_metadata",
]
