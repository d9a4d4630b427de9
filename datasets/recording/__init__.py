"""Recording: the custom message definitions and the log writers (MCAP, ROS 1 bag, ROS 2 bags).

``LogWriter`` serialises whole per-topic arrays at once with numpy byte templates of the CDR and
ROS 1 encodings and writes them in log-time order; ``msgs`` registers the project's
``preshape_msgs`` types in rosbags typestores and gives the definition texts every log embeds.
"""

from __future__ import annotations

from preshape.datasets.recording import msgs
from preshape.datasets.recording.containers import METADATA_TOPIC
from preshape.datasets.recording.writer import FORMATS, LogWriter

__all__ = ["FORMATS", "METADATA_TOPIC", "LogWriter", "msgs"]
