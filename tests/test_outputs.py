"""Outputs are written whole or not at all, never through a link, never over a file without
--force: through the real command lines (simulate, record, train, dataset import) and the
writer itself."""

from __future__ import annotations

import contextlib
import io
import os
from collections.abc import Iterator
from pathlib import Path

import pytest
import structlog

from tests.test_training import write_labelled_log
from uwbposed import outputs
from uwbposed.cli import main
from uwbposed.exits import EX_CANTCREAT, EX_USAGE
from uwbposed.model import PostureModel
from uwbposed.training import export


@pytest.fixture(autouse=True)
def _restore_logging() -> Iterator[None]:
    """`record` and `train` configure structlog for this process: put the defaults back."""
    yield
    structlog.reset_defaults()


def _cli(*argv: str) -> tuple[int, str]:
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        rc = main(list(argv))
    return rc, err.getvalue()


def _one_line(err: str) -> str:
    lines = [x for x in err.strip().splitlines() if x.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def test_an_existing_file_needs_force(tmp_path: Path) -> None:
    out = tmp_path / "up.uwblog"
    out.write_text("mine\n")
    rc, err = _cli("simulate", "up:1", "--output", str(out))
    assert rc == EX_CANTCREAT and "a file is already there; add --force" in _one_line(err)
    assert out.read_text() == "mine\n"
    assert _cli("simulate", "up:1", "--output", str(out), "--force")[0] == 0
    assert out.read_text().startswith("# uwbposed-log 1\n")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["up.uwblog"]  # no temporary file left


def test_a_link_is_never_written_through(tmp_path: Path) -> None:
    victim = tmp_path / "victim.txt"
    victim.write_text("precious\n")
    link = tmp_path / "out.uwblog"
    link.symlink_to(victim)
    rc, err = _cli("simulate", "up:1", "--output", str(link))
    assert rc == EX_CANTCREAT and "a link is already there" in _one_line(err)
    assert _cli("simulate", "up:1", "--output", str(link), "--force")[0] == 0
    assert victim.read_text() == "precious\n"  # the link itself was replaced, not what it points to
    assert not link.is_symlink() and link.read_text().startswith("# uwbposed-log 1\n")
    dangling = tmp_path / "dangling.uwblog"
    dangling.symlink_to(tmp_path / "nowhere")
    assert _cli("simulate", "up:1", "--output", str(dangling))[0] == EX_CANTCREAT
    assert not (tmp_path / "nowhere").exists()


def test_a_planted_temporary_link_receives_nothing(tmp_path: Path, tiny_model: Path) -> None:
    victim = tmp_path / "victim.bin"
    victim.write_bytes(b"precious")
    out = tmp_path / "model.onnx"
    (tmp_path / "model.onnx.tmp").symlink_to(victim)  # where the old writer put its temporary file
    import onnx

    export.save(onnx.load(str(tiny_model)), out)
    assert victim.read_bytes() == b"precious"
    PostureModel.load(out)


def test_record_refuses_an_existing_output_before_opening_the_port(tmp_path: Path) -> None:
    out = tmp_path / "r.uwblog"
    out.write_text("mine\n")
    rc, err = _cli("record", "--port", "/dev/uwbposed-none", "--output", str(out))
    assert rc == EX_CANTCREAT and "a file is already there" in _one_line(err)
    assert out.read_text() == "mine\n"


def test_train_refuses_an_existing_card_before_fitting(tmp_path: Path) -> None:
    logs = tmp_path / "logs"
    logs.mkdir()
    for wi, wearer in enumerate(("ann", "ben")):
        for pi, posture in enumerate(("standby", "up")):
            write_labelled_log(logs / f"{wearer}-{posture}.uwblog", posture, wearer, 0.5 + 0.6 * pi + 0.02 * wi)
    model = tmp_path / "m.onnx"
    model.with_suffix(".md").write_text("my notes\n")
    argv = ["train", "--data", str(logs), "--nodes", "2,3,4", "--model", "svm-paper", "--no-lowo", "--quick",
            "--output", str(model)]
    rc, err = _cli(*argv)
    assert rc == EX_CANTCREAT and "m.md: a file is already there" in _one_line(err)
    assert not model.exists() and model.with_suffix(".md").read_text() == "my notes\n"
    assert _cli(*argv, "--force")[0] == 0
    assert PostureModel.load(model) and model.with_suffix(".md").read_text().startswith("# Model card")
    npz = tmp_path / "ds.npz"
    assert _cli("dataset", "import", str(logs), "--nodes", "2,3,4", "--output", str(npz))[0] == 0
    rc, err = _cli("dataset", "import", str(logs), "--nodes", "2,3,4", "--output", str(npz))
    assert rc == EX_CANTCREAT and "ds.npz: a file is already there" in _one_line(err)


@pytest.mark.parametrize("wearer", ["w\nx", "w\x00", "w\x1b[31m", "", "a/b", "x" * 65])
def test_a_bad_wearer_name_is_one_line(tmp_path: Path, wearer: str) -> None:
    out = tmp_path / "w.uwblog"
    rc, err = _cli("simulate", "up:1", "--wearer", wearer, "--output", str(out))
    assert rc == EX_USAGE and _one_line(err).startswith("error: --wearer: ")
    assert not out.exists()


def test_a_failed_write_leaves_nothing(tmp_path: Path) -> None:
    out = tmp_path / "x.txt"
    with pytest.raises(RuntimeError), outputs.atomic(out) as f:
        f.write("half")
        raise RuntimeError("stopped")
    assert list(tmp_path.iterdir()) == []
    outputs.write_text(os.devnull, "a stream is written, never replaced\n")
    assert Path(os.devnull).is_char_device()
