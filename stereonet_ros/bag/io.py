"""rosbag2 reading and writing with `rosbags` (no ROS needed), shared by replay, play and the
sample-bag writer: opening with clear errors, finding the stereo topics, building messages."""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import pathlib
import types
from collections.abc import Iterator
from typing import Any

import numpy as np
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import Reader as Rosbag2Reader
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from stereonet_ros.pipeline import message_factory
from stereonet_ros.pipeline.messages import stamp_to_ns

IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
INFO_TYPE = message_factory.INFO_TYPE
STORAGES = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}
# The node's relative input names; a bag holds them under some namespace, e.g. /stereo/left/image_rect.
DEFAULT_SUFFIXES = {"left_image": "left/image_rect", "right_image": "right/image_rect",
                    "left_info": "left/camera_info", "right_info": "right/camera_info"}
TOPIC_FLAGS = tuple("--" + role.replace("_", "-") for role in DEFAULT_SUFFIXES)  # the commands' topic options
OUTPUT_TOPICS = {"disparity": "stereo_msgs/msg/DisparityImage", "depth/image": "sensor_msgs/msg/Image",
                 "depth/camera_info": INFO_TYPE, "confidence": "sensor_msgs/msg/Image"}
POINTS_TOPIC = ("points2", "sensor_msgs/msg/PointCloud2")  # written only when publish_points asks for it


class BagError(RuntimeError):
    """A bag that cannot be used: missing, corrupt, truncated, or without the topics asked for."""


class MessageDecodeError(BagError):
    """One message whose payload cannot be deserialised (damaged, truncated, another type)."""


def decode_message(reader, raw: bytes, msgtype: str) -> tuple[Any, int]:
    """(message, header stamp in ns) of one stored payload, or MessageDecodeError: rosbags raises
    several kinds for damaged CDR, so they become one that the caller can count and skip."""
    try:
        msg = reader.deserialize(raw, msgtype)
        return msg, stamp_to_ns(msg.header.stamp)
    except Exception as error:
        raise MessageDecodeError(f"{type(error).__name__}: {error}") from error


def jazzy_typestore():
    return get_typestore(Stores.ROS2_JAZZY)


class BagReader(AnyReader):
    """rosbags' AnyReader on one bag, where a directory is always a rosbag2 recording, whatever
    its name, and a file named *.bag a ROS 1 bag.

    AnyReader decides by the name alone (a path ending in .bag is ROS 1), but `ros2 bag record -o
    run.bag` makes a rosbag2 folder named run.bag. rosbags has no option for this, so after
    AnyReader's own set-up the folder gets rosbags' rosbag2 Reader, as any other folder does; the
    rest (type definitions from the bag, deserialisation) is AnyReader's, through ``is2``."""

    def __init__(self, path: pathlib.Path, *, default_typestore=None) -> None:
        super().__init__([path], default_typestore=default_typestore)
        if path.is_dir() and not self.is2:
            self.is2 = True
            self.readers = [Rosbag2Reader(path)]


@contextlib.contextmanager
def bag_reader(path: str | pathlib.Path) -> Iterator[AnyReader]:
    """The bag (a rosbag2 folder, a bare .mcap/.db3 file or a ROS 1 .bag file) as a BagReader,
    opened, closed when the ``with`` block ends. Types come from the bag's stored definitions where
    it has them, else from ROS 2 Jazzy's, so bags recorded with other message versions still
    decode. A bag that cannot be opened raises BagError."""
    path = pathlib.Path(path)
    if not path.exists():
        raise BagError(f"input bag not found: {path}")
    with contextlib.ExitStack() as stack:
        try:
            reader = stack.enter_context(BagReader(path, default_typestore=jazzy_typestore()))
        except Exception as error:  # rosbags raises several kinds for corrupt metadata or storage
            problem = f"cannot open bag {path}: {type(error).__name__}: {error}"
            reader = SalvagedMcap.open(path, problem)  # a recording cut short: keep what precedes the damage
        yield reader


@dataclasses.dataclass(frozen=True)
class SalvagedConnection:
    id: int
    topic: str
    msgtype: str
    msgcount: int
    msgdef: Any
    digest: str = ""


class SalvagedMcap:
    """The readable part of an mcap recording whose end is missing or damaged (a recorder killed,
    a disk that filled up): rosbags needs the summary at the file's end and reads nothing, so the
    records are streamed from the start up to the damage with the ``mcap`` package. Offers what
    the replay uses of AnyReader (connections, messages, deserialize); ``damage`` says where and
    why reading stopped."""

    def __init__(self, file: pathlib.Path, connections: list[SalvagedConnection], damage: str) -> None:
        self.file, self.connections, self.damage = file, connections, damage
        self.typestore = jazzy_typestore()

    @classmethod
    def open(cls, path: pathlib.Path, problem: str) -> SalvagedMcap:
        """Salvage ``path`` (a bag folder or an .mcap file), or raise BagError(problem) when it
        is not an mcap recording or nothing at all can be read."""
        files = sorted(path.glob("*.mcap")) if path.is_dir() else [path] if path.suffix == ".mcap" else []
        if len(files) != 1:
            raise BagError(problem)
        try:
            from mcap.records import Channel, Message, Schema
        except ImportError as error:
            raise BagError(problem + " (install the mcap package to salvage a damaged recording)") from error
        schemas, channels, counts = {}, {}, collections.Counter()
        damage = ""
        try:
            for record in _mcap_records(files[0]):
                if isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    channels[record.id] = record
                elif isinstance(record, Message):
                    counts[record.channel_id] += 1
        except Exception as error:  # the damage: a record cut short, a bad length, a bad chunk
            damage = f"{type(error).__name__}: {error}".rstrip(": ")
        if not counts:
            raise BagError(problem + "; no message could be salvaged from its start")
        connections = [SalvagedConnection(id=channel.id, topic=channel.topic, msgtype=schemas[channel.schema_id].name,
                                          msgcount=counts[channel.id],
                                          msgdef=types.SimpleNamespace(data=schemas[channel.schema_id].data.decode()))
                       for channel in channels.values() if channel.schema_id in schemas]
        return cls(files[0], connections, damage or "the file ends before its summary")

    def messages(self, connections=None):
        """(connection, log time ns, CDR bytes) in file order, up to the damage."""
        from mcap.records import Message
        by_id = {c.id: c for c in (connections or self.connections)}
        with contextlib.suppress(Exception):  # the damage ends the stream; open() already said where
            for record in _mcap_records(self.file):
                if isinstance(record, Message) and record.channel_id in by_id:
                    yield by_id[record.channel_id], record.log_time, record.data

    def deserialize(self, raw: bytes, msgtype: str):
        return self.typestore.deserialize_cdr(raw, msgtype)


def _mcap_records(file: pathlib.Path):
    from mcap.stream_reader import StreamReader
    with open(file, "rb") as handle:
        yield from StreamReader(handle).records


@dataclasses.dataclass(frozen=True)
class StereoTopics:
    left_image: str
    right_image: str
    left_info: str | None
    right_info: str | None

    @property
    def namespace(self) -> str:
        """Where the outputs go: the part of the left image topic before its 'left...' segment."""
        parts = self.left_image.strip("/").split("/")
        for index in range(len(parts) - 1, -1, -1):
            if "left" in parts[index]:
                return "/" + "/".join(parts[:index]) if index else ""
        return ""

    def output(self, name: str) -> str:
        return f"{self.namespace}/{name}"


def resolve_topics(topics: dict[str, str], *, left_image: str | None = None, right_image: str | None = None,
                   left_info: str | None = None, right_info: str | None = None,
                   infos_optional: bool = False, image_name: str = "image_rect") -> StereoTopics:
    """Pick the four input topics from ``topics`` (name -> message type).

    Given names must exist with the right type. Missing ones default to the node's names under
    one namespace: a topic ending in e.g. 'left/image_rect' (or '.../compressed'). When that fails,
    BagError lists the bag's image and camera_info topics and the flags to pass. With
    infos_optional, a bag with no camera_info topic at all gives None for both infos. image_name:
    the images' default name, image_rect, or image_raw for raw images that are rectified here.
    """
    chosen = {"left_image": _pick("left_image", left_image, topics, None, image_name),
              "right_image": _pick("right_image", right_image, topics, None, image_name)}
    no_infos = INFO_TYPE not in topics.values() and left_info is None and right_info is None
    for role, name, image in (("left_info", left_info, chosen["left_image"]),
                              ("right_info", right_info, chosen["right_image"])):
        chosen[role] = None if (infos_optional and no_infos) else _pick(role, name, topics, image)
    return StereoTopics(**chosen)


def _pick(role: str, name: str | None, topics: dict[str, str], image_topic: str | None,
          image_name: str = "image_rect") -> str:
    flag = "--" + role.replace("_", "-")
    wanted = IMAGE_TYPES if role.endswith("image") else (INFO_TYPE,)
    if name is not None:
        if name not in topics:
            raise BagError(f"topic {name} ({flag}) is not in the bag\n" + _listing(topics))
        if topics[name] not in wanted:
            raise BagError(f"topic {name} has type {topics[name]}, expected {' or '.join(wanted)}")
        return name
    suffix = DEFAULT_SUFFIXES[role].replace("image_rect", image_name)
    candidates = sorted(t for t, kind in topics.items() if kind in wanted
                        and (t.endswith("/" + suffix) or t.endswith("/" + suffix + "/compressed") or t == suffix))
    if image_topic is not None:
        # Prefer the info beside its image (same namespace).
        namespace = image_topic.removesuffix("/compressed").rsplit("/", 2)[0]
        candidates = [c for c in candidates if c.startswith(namespace + "/")] or candidates
    if len(candidates) != 1:
        problem = "no topic" if not candidates else f"several topics ({', '.join(candidates)})"
        raise BagError(f"{problem} ending in '{suffix}' for {flag}\n" + _listing(topics))
    return candidates[0]


def _listing(topics: dict[str, str]) -> str:
    images = sorted(t for t, kind in topics.items() if kind in IMAGE_TYPES)
    infos = sorted(t for t, kind in topics.items() if kind == INFO_TYPE)
    lines = ["image topics in the bag: " + (", ".join(images) or "none"),
             "camera_info topics in the bag: " + (", ".join(infos) or "none")]
    if images and infos:
        left = next((t for t in images if "left" in t), images[0])
        right = next((t for t in images if "right" in t), images[-1])
        left_info = next((t for t in infos if "left" in t), infos[0])
        right_info = next((t for t in infos if "right" in t), infos[-1])
        lines.append(f"try: --left-image {left} --right-image {right} --left-info {left_info} "
                     f"--right-info {right_info}")
    return "\n".join(lines)


def topic_counts(connections) -> dict[str, dict[str, int]]:
    """{"image": {topic: messages}, "camera_info": {...}}: a bag's image and camera_info topics
    (sorted) with their message counts as the bag's index gives them (a topic may span several
    connections)."""
    counts = {"image": collections.Counter(), "camera_info": collections.Counter()}
    for connection in connections:
        kind = "image" if connection.msgtype in IMAGE_TYPES else "camera_info" if connection.msgtype == INFO_TYPE \
            else None
        if kind is not None:
            counts[kind][connection.topic] += connection.msgcount
    return {kind: dict(sorted(counter.items())) for kind, counter in counts.items()}


class MessageFactory(message_factory.MessageFactory):
    """The shared message factory (pipeline/message_factory.py) over rosbags' classes (Jazzy
    definitions), with their CDR serialisation."""

    def __init__(self, typestore=None) -> None:
        self.typestore = typestore or jazzy_typestore()
        super().__init__(self.typestore.types, byte_array=lambda data: np.frombuffer(data, dtype=np.uint8))

    def serialize(self, msg) -> memoryview:
        return self.typestore.serialize_cdr(msg, msg.__msgtype__)


@contextlib.contextmanager
def bag_writer(path: pathlib.Path, storage: str) -> Iterator[Writer]:
    """A rosbags Writer on a new rosbag2 folder (rosbag2 format 9), for a ``with`` block:
    finished (metadata written, storage closed) on exit, also when the body raises."""
    if storage not in STORAGES:
        raise ValueError(f"storage must be one of {sorted(STORAGES)}, got {storage!r}")
    with Writer(path, version=9, storage_plugin=STORAGES[storage]) as writer:
        yield writer
