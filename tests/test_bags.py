"""Bag import: real rosbag2 (sqlite3) files written here with rosbags, in the dataset's layout."""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np
import pytest

from uwbposed.cli.train import cmd_dataset_import
from uwbposed.training.bags import iter_dataset_dir, read_bag
from uwbposed.training.dataset import Dataset, Recording, frames_dataset
from uwbposed.types import POSTURES, pairs_of

NODES = (2, 3, 4)
T0 = 1_700_000_000.0


def distance(a: int, b: int, k: int, posture_index: int) -> float:
    """A deterministic distance per pair, cycle and posture, in whole centimetres."""
    return round(0.5 + 0.1 * a + 0.05 * b + 0.2 * posture_index + 0.01 * (k % 3), 2)


def write_bag(folder: Path, posture_index: int, cycles: int = 30, period: float = 0.076) -> int:
    """One bag like the dataset's: every pair on both topics (A/B and B/A), header stamps set."""
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    Range = ts.types["sensor_msgs/msg/Range"]
    Header = ts.types["std_msgs/msg/Header"]
    Time = ts.types["builtin_interfaces/msg/Time"]
    written = 0
    with Writer(folder, version=8) as w:
        conns = {}
        for a, b in pairs_of(NODES):
            for x, y in ((a, b), (b, a)):
                conns[(x, y)] = w.add_connection(f"/uwb/tof/n_{x}/n_{y}/distance", Range.__msgtype__, typestore=ts)
        # A topic of another type in the same bag must be ignored.
        other = w.add_connection("/rosout_like", "std_msgs/msg/String", typestore=ts)
        w.write(
            other, int(T0 * 1e9), ts.serialize_cdr(ts.types["std_msgs/msg/String"](data="hi"), "std_msgs/msg/String")
        )
        for k in range(cycles):
            for j, (a, b) in enumerate(pairs_of(NODES)):
                t = T0 + k * period + j * 0.01
                sec = int(t)
                stamp = Time(sec=sec, nanosec=round((t - sec) * 1e9))
                msg = Range(
                    header=Header(stamp=stamp, frame_id=""),
                    radiation_type=0,
                    field_of_view=0.0,
                    min_range=0.0,
                    max_range=0.0,
                    range=distance(a, b, k, posture_index),
                )
                raw = ts.serialize_cdr(msg, Range.__msgtype__)
                for key in ((a, b), (b, a)):
                    w.write(conns[key], int(t * 1e9), raw)
                written += 1
    return written


@pytest.fixture
def bag_root(tmp_path: Path) -> Path:
    root = tmp_path / "bags"
    for wearer in ("alice", "bob"):
        for posture in ("nothing", "up"):
            folder = root / wearer / posture
            folder.parent.mkdir(parents=True, exist_ok=True)
            write_bag(folder, POSTURES.index("standby" if posture == "nothing" else posture))
    return root


def test_read_bag_samples(bag_root: Path) -> None:
    samples = read_bag(bag_root / "alice" / "up")
    # 30 cycles x 3 pairs, each read once although published on both topics.
    assert len(samples) == 90
    assert {(s.a, s.b) for s in samples} == set(pairs_of(NODES))
    assert all(s.a < s.b for s in samples)
    assert samples == sorted(samples)
    first = samples[0]
    assert first.t == pytest.approx(T0, abs=1e-6)
    assert first.metres == distance(2, 3, 0, POSTURES.index("up"))


def test_dataset_dir_labels_and_frames(bag_root: Path) -> None:
    recs = list(iter_dataset_dir(bag_root))
    assert [(r.wearer, r.label) for r in recs] == [
        ("alice", "standby"),
        ("alice", "up"),
        ("bob", "standby"),
        ("bob", "up"),
    ]
    ds = frames_dataset(recs, NODES)
    assert ds.nodes == NODES and ds.pairs == pairs_of(NODES)
    assert ds.wearers == ["alice", "bob"]
    assert set(ds.y.tolist()) == {POSTURES.index("standby"), POSTURES.index("up")}
    # 30 cycles of 76 ms is ~2.2 s: ~33 frames at 15 Hz per recording.
    per_rec = np.bincount(ds.segment)
    assert len(per_rec) == 4 and all(28 <= n <= 34 for n in per_rec)
    up = ds.X[ds.y == POSTURES.index("up")]
    assert up[:, 0].min() >= distance(2, 3, 0, 1) - 1e-6  # (2,3) column holds the (2,3) distances
    assert np.all(np.diff(ds.t[ds.segment == 0]) == pytest.approx(1 / 15, abs=1e-6))


def test_import_command_writes_npz(bag_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import argparse

    out = tmp_path / "ds.npz"
    args = argparse.Namespace(paths=[str(bag_root)], output=str(out), nodes=NODES, rate=15.0)
    assert cmd_dataset_import(args) == 0
    ds = Dataset.load(out)
    assert ds.nodes == NODES and len(ds.X) > 100
    assert "4 recordings" in capsys.readouterr().out


def test_a_bag_folder_names_any_posture(tmp_path: Path) -> None:
    """A folder of a posture the project never heard of is that class; one whose name cannot be a
    class is refused, naming the folder."""
    for name in ("juggle", "nothing"):
        (tmp_path / "bags" / "carol").mkdir(parents=True, exist_ok=True)
        write_bag(tmp_path / "bags" / "carol" / name, 0, cycles=3)
    recs = list(iter_dataset_dir(tmp_path / "bags"))
    assert [r.label for r in recs] == ["juggle", "standby"]
    assert frames_dataset(recs, NODES).classes == ("standby", "juggle")  # the paper's first, then the rest
    bad = tmp_path / "bags" / "carol" / "Jump Jacks"
    write_bag(bad, 0, cycles=3)
    with pytest.raises(ValueError, match=rf"^{re.escape(str(bad))}: the folder name is the posture's: posture name "
                                         r"'Jump Jacks' must be lower-case"):
        list(iter_dataset_dir(tmp_path / "bags"))


def test_import_refuses_an_empty_dir(tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match=r"no <wearer>/<posture>/metadata\.yaml"):
        list(iter_dataset_dir(tmp_path / "empty"))


# The real recordings beside the repository (../shared), or where UWBPOSED_DATASET points.
SHARED = Path(
    os.environ.get("UWBPOSED_DATASET", Path(__file__).resolve().parents[2] / "shared" / "datasets" / "uwb-posture")
)


@pytest.mark.skipif(not (SHARED / "person1" / "nothing").is_dir(), reason="../shared/datasets/uwb-posture absent")
def test_real_dataset_bag() -> None:
    samples = read_bag(SHARED / "person1" / "nothing")
    assert len(samples) > 1000
    assert {(s.a, s.b) for s in samples} <= {(a, b) for a in range(1, 7) for b in range(a + 1, 7)}
    assert all(0.05 < s.metres < 6.0 for s in samples)
    ds = frames_dataset([Recording("person1", "standby", samples, "nothing")])
    assert ds.nodes == (2, 3, 4, 5, 6) and len(ds.X) > 400
