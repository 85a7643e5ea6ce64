"""Import without ROS: ROS 2 bags of ``sensor_msgs/msg/Range`` and labelled .uwblog files.

The paper's dataset is ``<root>/<wearer>/<posture>/<posture>_0.db3``: one bag per wearer and
posture, topics ``/uwb/tof/n_A/n_B/distance``. Every unordered pair is published on both topics
(A/B and B/A) with the same value; only the A < B topic is read.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from uwbposed.config import recorded_format
from uwbposed.training.dataset import Recording, normalise_label
from uwbposed.types import RangeSample
from uwbposed.uwblog import open_uwblog

_TOPIC = re.compile(r"/uwb/tof/n_(\d+)/n_(\d+)/distance")
RANGE_TYPE = "sensor_msgs/msg/Range"


def read_bag(path: str | Path) -> list[RangeSample]:
    """The range samples of one rosbag2 folder (or .db3 file), sorted by header stamp."""
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    typestore = get_typestore(Stores.ROS2_HUMBLE)
    p = Path(path)
    folder = p.parent if p.suffix in (".db3", ".mcap") else p
    samples: list[RangeSample] = []
    with Reader(folder) as reader:
        conns = []
        for c in reader.connections:
            m = _TOPIC.fullmatch(c.topic)
            if m and c.msgtype == RANGE_TYPE and int(m[1]) < int(m[2]):
                conns.append(c)
        pair = {c.id: tuple(int(x) for x in _TOPIC.fullmatch(c.topic).groups()) for c in conns}  # type: ignore[union-attr]
        for conn, _ts, raw in reader.messages(connections=conns):
            msg: Any = typestore.deserialize_cdr(raw, conn.msgtype)
            a, b = pair[conn.id]
            t = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
            samples.append(RangeSample(t, a, b, float(round(msg.range, 4))))
    samples.sort()
    return samples


def iter_dataset_dir(root: str | Path) -> Iterator[Recording]:
    """Every bag under ``root/<wearer>/<posture>/`` as a Recording (label from the folder: any
class name, ``nothing`` read as ``standby``)."""
    base = Path(root)
    if not base.is_dir():
        raise FileNotFoundError(f"{base}: no such dataset folder")
    found = False
    for meta in sorted(base.glob("*/*/metadata.yaml")):
        folder = meta.parent
        found = True
        try:
            label = normalise_label(folder.name)
        except ValueError as e:
            raise ValueError(f"{folder}: the folder name is the posture's: {e}") from None
        yield Recording(
            wearer=folder.parent.name,
            label=label,
            samples=read_bag(folder),
            source=str(folder.relative_to(base)),
        )
    if not found:
        raise FileNotFoundError(f"{base}: no <wearer>/<posture>/metadata.yaml bags found")


def read_uwblog_recording(path: str | Path, wearer: str | None = None, fmt: str | None = None) -> Recording:
    """A labelled .uwblog (``# label:`` header, as ``uwbposed record --label`` and ``uwbposed
    collect`` write): its label is any class name. Its lines are read in ``fmt`` (a command
    line's ``--format``), else the format its header names (``# format:``, written by
    ``record`` and ``collect``), else the TIERS format."""
    log = open_uwblog(path)
    label = log.header.get("label")
    if not label:
        raise ValueError(f"{path}: no '# label:' header; record it with --label POSTURE")
    try:
        label = normalise_label(label)
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None
    parser = recorded_format(fmt, log.header, path)
    samples = [s for line in log.lines() if (s := parser.parse(line.t, line.text)) is not None]
    return Recording(
        wearer=wearer or log.header.get("wearer", Path(path).stem),
        label=label,
        samples=samples,
        source=str(path),
    )
