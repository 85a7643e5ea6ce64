"""Labelled frame datasets for training and evaluation.

Recordings (ROS 2 bags of the paper's dataset, or labelled .uwblog files) become RangeSamples,
and the one FrameAssembler the daemon uses turns them into frames. A dataset keeps, per frame,
its wearer and its recording (segment), so evaluation can leave one wearer out and temporal
features never run across two recordings.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from uwbposed import outputs
from uwbposed.frames import DEFAULT_RATE_HZ, DEFAULT_STALE_S, FrameAssembler
from uwbposed.types import POSTURES, RangeSample, check_class_name, pairs_of

BODY_NODES: tuple[int, ...] = (2, 3, 4, 5, 6)
"""The paper's five body nodes in the dataset's numbering (wrists 2,3; ankles 4,5; belly 6)."""

# Folder names in the recordings that differ from our class names.
LABEL_ALIASES = {"nothing": "standby"}


def normalise_label(name: str) -> str:
    """A recording's label as a class name (``nothing`` is ``standby``); ValueError if it cannot
    be one (:func:`uwbposed.types.check_class_name`)."""
    return check_class_name(LABEL_ALIASES.get(name, name))


def classes_of(labels: Iterable[str]) -> tuple[str, ...]:
    """The classes of a set of recordings' labels: the paper's postures among them in the paper's
    order, then any others alphabetically (the same labels always give the same class order)."""
    found = set(labels)
    return (*(p for p in POSTURES if p in found), *sorted(found - set(POSTURES)))


@dataclass
class Recording:
    """The samples of one recording of one wearer holding one posture."""

    wearer: str
    label: str
    samples: list[RangeSample]
    source: str


@dataclass
class Dataset:
    """Frames with labels. Row i of X is the frame at t[i] of recording segment[i]."""

    X: npt.NDArray[np.float32]  # (n, n_pairs) metres
    y: npt.NDArray[np.int64]  # (n,) index into classes
    t: npt.NDArray[np.float64]  # (n,) frame time (s)
    wearer: npt.NDArray[np.str_]  # (n,)
    segment: npt.NDArray[np.int64]  # (n,) recording index
    classes: tuple[str, ...]
    nodes: tuple[int, ...]
    rate_hz: float = DEFAULT_RATE_HZ

    @property
    def pairs(self) -> tuple[tuple[int, int], ...]:
        return pairs_of(self.nodes)

    @property
    def wearers(self) -> list[str]:
        return sorted(set(self.wearer.tolist()))

    def subset(self, mask: npt.NDArray[np.bool_]) -> Dataset:
        return Dataset(
            self.X[mask], self.y[mask], self.t[mask], self.wearer[mask], self.segment[mask],
            self.classes, self.nodes, self.rate_hz,
        )

    def select_nodes(self, nodes: Sequence[int]) -> Dataset:
        """The same frames over a subset of the nodes (columns of their pairs)."""
        keep = pairs_of(tuple(nodes))
        cols = [self.pairs.index(p) for p in keep]
        return Dataset(
            self.X[:, cols], self.y, self.t, self.wearer, self.segment,
            self.classes, tuple(sorted(nodes)), self.rate_hz,
        )

    def save(self, path: str | Path, *, force: bool = False) -> None:
        """The frames as one .npz, written as uwbposed.outputs writes every output."""
        with outputs.atomic(path, force=force, binary=True) as f:
            np.savez_compressed(
                f, X=self.X, y=self.y, t=self.t, wearer=self.wearer, segment=self.segment,
                classes=np.array(self.classes), nodes=np.array(self.nodes), rate_hz=self.rate_hz,
            )

    @classmethod
    def load(cls, path: str | Path) -> Dataset:
        with np.load(path, allow_pickle=False) as z:
            return cls(
                z["X"], z["y"], z["t"], z["wearer"], z["segment"],
                tuple(str(c) for c in z["classes"]), tuple(int(n) for n in z["nodes"]),
                float(z["rate_hz"]),
            )


def frames_dataset(
    recordings: Iterable[Recording],
    nodes: Sequence[int] = BODY_NODES,
    rate_hz: float = DEFAULT_RATE_HZ,
    stale_s: float = DEFAULT_STALE_S,
    classes: tuple[str, ...] | None = None,
) -> Dataset:
    """Frames of every recording, made by the daemon's own assembler. ``classes``: the class
    order (a model's); default: the recordings' own labels (:func:`classes_of`)."""
    recordings = list(recordings)
    if classes is None:
        classes = classes_of(r.label for r in recordings)
    xs, ys, ts, ws, segs = [], [], [], [], []
    for i, rec in enumerate(recordings):
        asm = FrameAssembler(tuple(nodes), rate_hz, stale_s)
        frames = list(asm.push_many(sorted(rec.samples)))
        if not frames:
            continue
        xs.append(np.stack([f.values for f in frames]))
        ts.append(np.array([f.t for f in frames]))
        n = len(frames)
        ys.append(np.full(n, classes.index(rec.label)))
        ws.append(np.full(n, rec.wearer))
        segs.append(np.full(n, i))
    if not xs:
        raise ValueError("no complete frames in these recordings for nodes " + ",".join(map(str, nodes)))
    return Dataset(
        np.concatenate(xs).astype(np.float32), np.concatenate(ys).astype(np.int64),
        np.concatenate(ts), np.concatenate(ws), np.concatenate(segs).astype(np.int64),
        classes, tuple(sorted(nodes)), rate_hz,
    )
