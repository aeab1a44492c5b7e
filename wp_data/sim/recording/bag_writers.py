"""Writing rig messages with the real writers: mcap_ros2's Writer, rosbags' ROS 1 / ROS 2 Writers.

Messages are `(log_ns, topic, msgtype, fields)` with `fields` nested plain values (dicts,
numbers, strings, numpy arrays, bytes for uint8[]), as `recorder.rig_messages` makes them.
Message definitions come from rosbags' stock typestores (ROS 2 Humble, ROS 1 Noetic).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np


def write_mcap(path: Path, msgs: list) -> None:
    from mcap_ros2.writer import Writer
    from rosbags.typesys import Stores, get_typestore
    store = get_typestore(Stores.ROS2_HUMBLE)
    with open(path, "wb") as f:
        writer = Writer(f)
        schemas = {}
        for log_ns, topic, msgtype, fields in msgs:
            if msgtype not in schemas:
                schemas[msgtype] = writer.register_msgdef(msgtype, store.generate_msgdef(msgtype, ros_version=2)[0])
            writer.write_message(topic, schemas[msgtype], _plain(fields), log_time=log_ns, publish_time=log_ns)
        writer.finish()


def _plain(value):
    """numpy arrays -> lists (mcap_ros2 encodes Python sequences); bytes stay bytes."""
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value


def _build(store, msgtype: str, fields: dict):
    """A rosbags message object of `msgtype` from nested plain fields (missing ones zeroed)."""
    from rosbags.typesys.store import Nodetype
    kwargs = {}
    for name, (node, spec) in store.fielddefs[msgtype][1]:
        value = fields.get(name)
        if node == Nodetype.NAME:
            kwargs[name] = _build(store, spec, value or {})
        elif node in (Nodetype.SEQUENCE, Nodetype.ARRAY):
            (inner_node, inner), _ = spec
            if inner_node == Nodetype.BASE and inner[0] != "string":
                buf = value if value is not None else []
                kwargs[name] = (np.frombuffer(buf, np.uint8) if isinstance(buf, bytes)
                                else np.asarray(buf, dtype=inner[0]))
            elif inner_node == Nodetype.NAME:
                kwargs[name] = [_build(store, inner, v) for v in (value or [])]
            else:
                kwargs[name] = list(value or [])
        else:
            kwargs[name] = value if value is not None else ("" if spec[0] == "string" else 0)
    return store.types[msgtype](**kwargs)


def write_rosbag(path: Path, msgs: list, version: int) -> None:
    from rosbags.typesys import Stores, get_typestore
    if version == 1:
        from rosbags.rosbag1 import Writer
        store = get_typestore(Stores.ROS1_NOETIC)
        writer, serialize = Writer(path), store.serialize_ros1
    else:
        from rosbags.rosbag2 import Writer
        store = get_typestore(Stores.ROS2_HUMBLE)
        writer, serialize = Writer(path, version=9), store.serialize_cdr
    with writer:
        conns = {}
        for log_ns, topic, msgtype, fields in msgs:
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, msgtype, typestore=store)
            writer.write(conns[topic], log_ns, serialize(_build(store, msgtype, fields), msgtype))
