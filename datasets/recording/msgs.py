"""The project's custom message definitions (``datasets/msgs/preshape_msgs/msg/*.msg``).

The ``.msg`` files are the single source of the log contract's custom types (docs/contracts.md).
This module loads them, registers them in rosbags typestores (ROS 2 Humble for CDR containers,
ROS 1 Noetic for bags, whose ``std_msgs/Header`` carries ``seq``), and gives the definition text
with all dependencies that every log embeds: the ``ros2msg`` concatenated format for MCAP schemas
and ROS 2 bags, the ROS 1 text and md5 for bag connections. rosbags computes the texts and
hashes, so they match what its readers and ROS tools expect.
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import TYPE_CHECKING

from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from preshape.datasets.errors import DatasetError

if TYPE_CHECKING:
    from rosbags.typesys.store import Typestore

__all__ = [
    "CUSTOM_TYPES",
    "MSG_DIR",
    "msg_texts",
    "register",
    "ros1_definition",
    "ros2_definition",
    "typestore",
]

#: Folder holding the ``preshape_msgs`` package's ``msg/*.msg`` files.
MSG_DIR = Path(__file__).resolve().parent.parent / "msgs" / "preshape_msgs" / "msg"

#: The custom message types, in ROS 2 naming.
CUSTOM_TYPES = (
    "preshape_msgs/msg/Intention",
    "preshape_msgs/msg/GraspConfigurations",
    "preshape_msgs/msg/TrialEvent",
)


@functools.cache
def msg_texts() -> dict[str, str]:
    """The ``.msg`` source text of every custom type, keyed by ROS 2 type name.

    Raises:
        DatasetError: a definition file is missing.
    """
    texts: dict[str, str] = {}
    for msgtype in CUSTOM_TYPES:
        path = MSG_DIR / f"{msgtype.rsplit('/', 1)[1]}.msg"
        try:
            texts[msgtype] = path.read_text(encoding="utf-8")
        except OSError as exc:
            raise DatasetError(f"{path}: cannot read message definition ({exc})") from None
    return texts


#: Standard types the log contract uses that rosbags' ROS 1 Noetic store lacks (``/tf``).
_STANDARD_FALLBACKS = {
    "tf2_msgs/msg/TFMessage": "geometry_msgs/TransformStamped[] transforms\n",
}


def register(store: Typestore) -> Typestore:
    """Add the custom types to a rosbags typestore (in place) and return it.

    Works for ROS 1 and ROS 2 stores alike: ``std_msgs/Header`` resolves to the store's own
    header. Standard types of the contract that the store lacks (``tf2_msgs/TFMessage`` in
    rosbags' Noetic store) are added from their upstream definitions. Registering twice is
    harmless.

    Raises:
        DatasetError: a definition does not parse, or clashes with a type already in the store.
    """
    types = {}
    for msgtype, text in msg_texts().items():
        try:
            types.update(get_types_from_msg(text, msgtype))
        except Exception as exc:  # rosbags raises TypesysError and parser errors
            raise DatasetError(f"{MSG_DIR}/{msgtype}: invalid message definition ({exc})") from exc
    for msgtype, text in _STANDARD_FALLBACKS.items():
        if msgtype not in store.fielddefs:
            types.update(get_types_from_msg(text, msgtype))
    try:
        store.register(types)
    except Exception as exc:
        raise DatasetError(f"cannot register preshape_msgs in the typestore ({exc})") from exc
    return store


@functools.cache
def typestore(ros_version: int) -> Typestore:
    """A typestore with the custom types: ROS 2 Humble (``ros_version=2``) or ROS 1 Noetic."""
    if ros_version not in (1, 2):
        raise DatasetError(f"ros_version: expected 1 or 2, got {ros_version}")
    store = get_typestore(Stores.ROS2_HUMBLE if ros_version == 2 else Stores.ROS1_NOETIC)
    return register(store)


@functools.cache
def ros2_definition(msgtype: str) -> tuple[str, str]:
    """``(ros2msg text with dependencies, RIHS01 hash)`` of a ROS 2 type (MCAP schema data)."""
    store = typestore(2)
    try:
        text, _ = store.generate_msgdef(msgtype, ros_version=2)
        return text, store.hash_rihs01(msgtype)
    except Exception as exc:
        raise DatasetError(f"{msgtype}: unknown message type ({exc})") from exc


@functools.cache
def ros1_definition(msgtype: str) -> tuple[str, str]:
    """``(ROS 1 full text with dependencies, md5)`` of a type, for bag connection headers."""
    store = typestore(1)
    try:
        return store.generate_msgdef(msgtype, ros_version=1)
    except Exception as exc:
        raise DatasetError(f"{msgtype}: unknown message type ({exc})") from exc
