"""Bad input through the real command line: one line naming the file, field or option, the
documented exit code, no traceback, and nothing opened or left behind.

Crafted configs (invalid UTF-8, a key given twice, a NUL byte, a node id past a C long, an
infinite fail-safe time), crafted models (metadata of the wrong size or type, a graph that fails
only when run), output paths that cannot be made, a busy port, header values that would break a
recording, and Ctrl-C while a replay ends.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import resource
import signal
import socket
import subprocess
import sys
import threading
import time
import tty
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import onnx
import pytest
import structlog
import yaml
from onnx import TensorProto, helper, numpy_helper

from tests.onnx_builders import looping_model
from uwbposed.cli import main
from uwbposed.devtools.simulate import SimOptions, parse_script, simulate
from uwbposed.exits import EX_CANTCREAT, EX_CONFIG, EX_INTERRUPTED, EX_IOERR, EX_UNAVAILABLE, EX_USAGE
from uwbposed.uwblog import UwblogWriter, open_uwblog

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(autouse=True)
def _restore_logging() -> Iterator[None]:
    """`run` and `replay` configure structlog for this process: put the defaults back."""
    yield
    structlog.reset_defaults()


def _cli(*argv: str) -> tuple[int, str, str]:
    """Exit code, stdout and stderr of ``uwbposed ARGV`` run in this process."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = main(list(argv))
        except SystemExit as e:  # the config loader exits 78 itself
            rc = int(e.code or 0)
    return rc, out.getvalue(), err.getvalue()


def _one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


@pytest.fixture(scope="module")
def log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("logs") / "up.uwblog"
    simulate(parse_script("up:2"), path, SimOptions(seed=3), header={"label": "up", "wearer": "zoe"})
    return path


def _config(tmp_path: Path, text: str | bytes, name: str = "bad.yaml") -> Path:
    path = tmp_path / name
    path.write_bytes(text.encode() if isinstance(text, str) else text)
    return path


# -- configs ---------------------------------------------------------------------------------

@pytest.mark.parametrize(("body", "needle"), [
    pytest.param(b"source:\n  replay: up.uwblog\nwearer: \"\xff\xfe\"\n",
                 "bad.yaml: not UTF-8 text (line 3: byte 0xff)", id="invalid-utf8"),
    pytest.param("source:\n  replay: up.uwblog\nwearer: a\nsource:\n  replay: other.uwblog\n",
                 "bad.yaml: not valid YAML (line 4, column 1): duplicate key 'source' (first on line 1)", id="dup-key"),
    pytest.param("source:\n  replay: {file: up.uwblog, file: up.uwblog}\n", "duplicate key 'file' (first on line 2)",
                 id="dup-key-in-a-flow-mapping"),
    pytest.param('source:\n  serial:\n    port: "/dev/ttyACM0\\0x"\n', "source.serial.port: contains a NUL byte",
                 id="nul-in-port"),
    pytest.param('source:\n  replay: up.uwblog\ncontrol:\n  socket: "/tmp/ctl\\0x"\n',
                 "control.socket: contains a NUL byte", id="nul-in-socket"),
    pytest.param("source:\n  replay: up.uwblog\nnodes: [2, 3, 4, 5, 6, 99999999999999999999999]\n",
                 "nodes.5: Input should be less than or equal to 65535", id="node-past-a-c-long"),
    pytest.param("source:\n  replay: up.uwblog\nrobots:\n  - {name: c, type: console, stall_s: .inf}\n",
                 "robots.0.stall_s: Input should be a finite number", id="stall-inf"),
    pytest.param("source:\n  replay: up.uwblog\nrobots:\n  - {name: c, type: console, stall_s: 3600}\n",
                 "robots.0.stall_s: Input should be less than or equal to 10", id="stall-an-hour"),
    pytest.param("source:\n  replay: up.uwblog\nposture:\n  gap_s: .nan\n",
                 "posture.gap_s: Input should be a finite number", id="gap-nan"),
    pytest.param("source:\n  serial: {port: /dev/ttyACM0, stall_timeout_s: 1e9}\n",
                 "source.serial.stall_timeout_s: Input should be less than or equal to 60", id="stall-timeout-huge"),
    pytest.param("source:\n  replay: up.uwblog\nx0: &x0 [a, a, a, a, a, a, a, a, a, a]\n"
                 + "".join(f"x{i}: &x{i} [{', '.join([f'*x{i - 1}'] * 10)}]\n" for i in range(1, 10)) + "robots: *x9\n",
                 "(top level): the config holds over 100000 items", id="aliases-of-aliases"),
    pytest.param("source:\n  replay: up.uwblog\nwearer: " + "[" * 3000 + "]" * 3000 + "\n",
                 "bad.yaml: not a config: lists or mappings nested too deeply to read", id="nested-too-deeply"),
])
@pytest.mark.parametrize("command", ["check-config", "run"])
def test_a_bad_config_is_one_line_and_exit_78(tmp_path: Path, log: Path, body: str | bytes, needle: str,
                                              command: str) -> None:
    (tmp_path / "up.uwblog").write_bytes(log.read_bytes())
    rc, out, err = _cli(command, "--config", str(_config(tmp_path, body)))
    assert rc == EX_CONFIG and out == ""
    line = _one_line(err)
    assert line.startswith("config error: ") and needle in line


def test_a_merged_mapping_may_override_a_key(tmp_path: Path, log: Path) -> None:
    """Not a duplicate key: a key over one merged in (``<<: *anchor``), as YAML means it."""
    cfg = _config(tmp_path, f"source:\n  replay: {log}\nrobots:\n  - &one {{name: a, type: console}}\n"
                            "  - <<: *one\n    name: b\n")
    rc, out, err = _cli("check-config", "--config", str(cfg))
    assert rc == 0, err
    assert [r["name"] for r in yaml.safe_load(out)["robots"]] == ["a", "b"]


def test_a_node_id_past_a_c_long_in_a_replay_config(tmp_path: Path, log: Path) -> None:
    """`replay --no-model` builds its frames from the config's nodes: an OverflowError there."""
    cfg = _config(tmp_path, f"source:\n  replay: {log}\nnodes: [2, 99999999999999999999999]\n")
    rc, _, err = _cli("replay", str(log), "--no-model", "--config", str(cfg))
    assert rc == EX_CONFIG and "nodes.1: Input should be less than or equal to 65535" in _one_line(err)


def test_check_config_masks_the_ui_token(tmp_path: Path, log: Path) -> None:
    cfg = _config(tmp_path, f"source:\n  replay: {log}\nui:\n  token: s3cret-t0ken-value\n")
    rc, out, err = _cli("check-config", "--config", str(cfg))
    assert rc == 0, err
    assert "s3cret-t0ken-value" not in out and "token: '***'" in out


# -- models ----------------------------------------------------------------------------------

def _with_spec(src: Path, dst: Path, **changes: object) -> Path:
    """A copy of the model with its feature spec's fields changed."""
    model = onnx.load(str(src))
    for prop in model.metadata_props:
        if prop.key == "uwbposed.feature_spec":
            prop.value = json.dumps(json.loads(prop.value) | changes)
    onnx.save(model, str(dst))
    return dst


def _failing_at_run_time(src: Path, dst: Path) -> Path:
    """A copy of the model whose probabilities go through a reshape to 7 columns and back, by a
    shape computed from the input (nothing to check or fold at load): loadable, with outputs of
    the right static shape, and failing on every batch whose size is not a multiple of 7."""
    model = onnx.load(str(src))
    g = model.graph
    probs = g.output[1].name
    inner = probs + "_inner"
    for node in g.node:
        node.output[:] = [inner if o == probs else o for o in node.output]
    n_classes = g.output[1].type.tensor_type.shape.dim[1].dim_value
    g.initializer.extend([numpy_helper.from_array(np.array([-1], np.int64), "odd_minus1"),
                          numpy_helper.from_array(np.array([7], np.int64), "odd_seven"),
                          numpy_helper.from_array(np.array([-1, n_classes], np.int64), "odd_back")])
    g.node.extend([
        helper.make_node("ReduceSum", [g.input[0].name], ["odd_sum"], keepdims=0),
        helper.make_node("Cast", ["odd_sum"], ["odd_sum_int"], to=TensorProto.INT64),
        helper.make_node("Sub", ["odd_sum_int", "odd_sum_int"], ["odd_zero"]),  # 0, known only at run time
        helper.make_node("Add", ["odd_seven", "odd_zero"], ["odd_columns"]),
        helper.make_node("Concat", ["odd_minus1", "odd_columns"], ["odd_shape"], axis=0),
        helper.make_node("Reshape", [inner, "odd_shape"], ["odd"]),
        helper.make_node("Reshape", ["odd", "odd_back"], [probs]),
    ])
    onnx.save(model, str(dst))
    return dst


_CRAFTED = {
    "window-1e15": ({"window": 10**15}, "uwbposed.feature_spec: window must be an integer from 1 to 1000"),
    "rate-0": ({"rate_hz": 0}, "uwbposed.feature_spec: rate_hz must be a number above 0"),
    "rate-a-string": ({"rate_hz": "fast"}, 'uwbposed.feature_spec: rate_hz must be a number above 0, at most 200, '
                                            'not "fast"'),
    "window-a-string": ({"window": "30"}, 'uwbposed.feature_spec: window must be an integer from 1 to 1000, not "30"'),
    "gap-inf": ({"gap_factor": float("inf")}, "uwbposed.feature_spec: gap_factor must be a number above 1"),
    "fails-at-run-time": (None, "the model fails on a test input"),
    "loop-for-a-frame": ("loop", "op Loop (control flow) in node 'forever' of the main graph"),
    "loop-in-an-if": ("if", "op If (control flow) in node 'choose' of the main graph"),
}


@pytest.fixture(scope="module", params=list(_CRAFTED))
def crafted(request: pytest.FixtureRequest, tiny_model: Path, tmp_path_factory: pytest.TempPathFactory,
            ) -> tuple[Path, str]:
    changes, needle = _CRAFTED[request.param]
    dst = tmp_path_factory.mktemp("crafted") / f"{request.param}.onnx"
    if changes in ("loop", "if"):
        model = looping_model(dst, nested="choose" if changes == "if" else None)
    elif changes is None:
        model = _failing_at_run_time(tiny_model, dst)
    else:
        assert isinstance(changes, dict)
        model = _with_spec(tiny_model, dst, **changes)
    return model, needle


def test_the_run_time_failure_is_real(tiny_model: Path, tmp_path: Path) -> None:
    """The crafted graph loads and fails only when run (what check-config let through)."""
    import onnxruntime as ort

    session = ort.InferenceSession(str(_failing_at_run_time(tiny_model, tmp_path / "odd.onnx")))
    n_features = session.get_inputs()[0].shape[1]
    session.run(None, {session.get_inputs()[0].name: np.zeros((7, n_features), np.float32)})
    with pytest.raises(Exception, match="Reshape"):
        session.run(None, {session.get_inputs()[0].name: np.zeros((1, n_features), np.float32)})


@pytest.mark.parametrize("command", ["check-config", "run", "replay"])
def test_a_crafted_model_is_one_line_and_exit_78(tmp_path: Path, log: Path, crafted: tuple[Path, str],
                                                 command: str) -> None:
    model, needle = crafted
    # `run` from a serial port that is not there: refused before anything is opened.
    cfg = _config(tmp_path, f"source:\n  serial:\n    port: /dev/uwbposed-none\nmodel: {model}\n")
    argv = ("replay", str(log), "--model", str(model)) if command == "replay" else (command, "--config", str(cfg))
    rc, _, err = _cli(*argv)
    assert rc == EX_CONFIG
    line = _one_line(err)
    assert str(model) in line and needle in line


def test_model_info_of_a_crafted_model(crafted: tuple[Path, str]) -> None:
    model, needle = crafted
    rc, _, err = _cli("model", "info", str(model))
    assert rc == EX_CONFIG
    line = _one_line(err)
    assert str(model) in line and needle in line


def test_a_crafted_base_model_of_enroll(tmp_path: Path, log: Path, crafted: tuple[Path, str]) -> None:
    model, needle = crafted
    out = tmp_path / "zoe.onnx"
    rc, _, err = _cli("enroll", "--base", str(model), "--output", str(out), str(log))
    assert rc == EX_CONFIG and not out.exists()  # a model that cannot run: 78 from every command
    line = _one_line(err)
    assert line.startswith("error: base model: ") and needle in line


# -- outputs, ports and header values ---------------------------------------------------------

def test_replay_jsonl_into_a_missing_folder(log: Path) -> None:
    rc, _, err = _cli("replay", str(log), "--no-model", "--jsonl", "/no/dir/x.jsonl")
    assert rc == EX_CANTCREAT
    assert _one_line(err) == "error: --jsonl /no/dir/x.jsonl: No such file or directory"


@pytest.mark.skipif(not Path("/dev/full").exists(), reason="no /dev/full")
def test_replay_jsonl_onto_a_full_disk(log: Path) -> None:
    """Every write fails (ENOSPC): the replay runs to its end and says so, exit 74 (a failed
    frame listener was logged with a traceback, and the replay exited 0)."""
    rc, _, err = _cli("replay", str(log), "--no-model", "--jsonl", "/dev/full")
    assert rc == EX_IOERR and "Traceback" not in err
    assert err.strip().splitlines()[-1] == "error: --jsonl /dev/full: No space left on device"


def test_replay_ui_on_a_busy_port(log: Path) -> None:
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        listen = f"127.0.0.1:{busy.getsockname()[1]}"
        rc, _, err = _cli("replay", str(log), "--no-model", "--ui", listen)
    assert rc == EX_UNAVAILABLE
    line = _one_line(err)
    assert line == f"error: --ui {listen}: cannot listen (Address already in use)"


@pytest.fixture
def pty_port() -> Iterator[str]:
    """A pseudo-terminal's slave as the serial port (8N1: what a Linux pty does)."""
    master, slave = os.openpty()
    try:
        yield os.ttyname(slave)
    finally:
        os.close(master)
        os.close(slave)


_PTY = ("--bytesize", "8", "--parity", "N", "--stopbits", "1", "--duration", "0.2")


def test_record_into_a_missing_folder(pty_port: str) -> None:
    rc, _, err = _cli("record", "--port", pty_port, *_PTY, "--output", "/no/dir/x.uwblog")
    assert rc == EX_CANTCREAT
    assert _one_line(err) == "error: --output /no/dir/x.uwblog: No such file or directory"


@pytest.mark.skipif(not Path("/dev/full").exists(), reason="no /dev/full")
def test_record_onto_a_full_disk(pty_port: str) -> None:
    rc, _, err = _cli("record", "--port", pty_port, *_PTY, "--output", "/dev/full")
    assert rc == EX_CANTCREAT
    assert _one_line(err) == "error: --output /dev/full: No space left on device"


def test_record_past_the_file_size_limit_keeps_what_was_written(tmp_path: Path) -> None:
    """Writes start failing (EFBIG, as a full disk fails them) while lines arrive: one error
    naming the file, exit 74, the records written so far kept (closing raised the error a second
    time, as a traceback)."""
    master, slave = os.openpty()
    tty.setraw(slave)
    out = tmp_path / "r.uwblog"
    limit = 8192

    def feed() -> None:
        with contextlib.suppress(OSError):  # the master is closed at the end
            for i in range(100_000):
                os.write(master, f"3;2;1.{i % 100:02d};1.55;0.00;0.00\r\n".encode() * 20)
                time.sleep(0.005)

    def limited() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    threading.Thread(target=feed, daemon=True).start()
    try:
        proc = subprocess.run([sys.executable, "-m", "uwbposed", "record", "--port", os.ttyname(slave), *_PTY[:-2],
                               "--duration", "30", "--output", str(out)], capture_output=True, text=True,
                              cwd=REPO, preexec_fn=limited, timeout=120)
    finally:
        os.close(master)
        os.close(slave)
    assert proc.returncode == EX_IOERR, proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr
    assert f"error: --output {out}: File too large" in proc.stderr.splitlines()
    log = open_uwblog(out)
    assert len(list(log.lines())) > 100 and log.bad_records <= 1  # (a line cut at the limit)


@pytest.mark.parametrize(("option", "value", "needle"), [
    ("--label", "up\nx", "error: --label: the value 'up\\nx' holds a line break"),
    ("--wearer", "zoe\rx", "error: --wearer: the value 'zoe\\rx' holds a line break"),
    ("--wearer", "zo\udcffe", "error: --wearer: the value 'zo\\udcffe' is not UTF-8 text"),  # argv's undecodable bytes
])
def test_record_refuses_a_header_value_before_opening_anything(tmp_path: Path, option: str, value: str,
                                                              needle: str) -> None:
    """Checked before the port or the file is opened: the port named does not even exist, and
    no partial file is left (the header was written line by line until the bad one)."""
    out = tmp_path / "r.uwblog"
    rc, _, err = _cli("record", "--port", "/dev/uwbposed-none", *_PTY, option, value, "--output", str(out))
    assert rc == EX_USAGE and _one_line(err) == needle
    assert not out.exists()


def test_record_names_a_bad_port_option(tmp_path: Path) -> None:
    rc, _, err = _cli("record", "--port", "ttyACM0", "--output", str(tmp_path / "r.uwblog"))
    assert rc == EX_USAGE
    assert _one_line(err).startswith("error: --port: 'ttyACM0' is not a serial device path")


def test_a_bad_header_leaves_no_partial_file(tmp_path: Path) -> None:
    out = tmp_path / "w.uwblog"
    with pytest.raises(ValueError, match="bad header entry 'label'"):
        UwblogWriter(out, {"wearer": "zoe", "label": "up\nx"})
    assert not out.exists()


def test_node_ids_on_the_command_line_are_bounded(tmp_path: Path, log: Path) -> None:
    rc, _, err = _cli("dataset", "import", str(log), "--nodes", "2,99999999999999999999999", "-o",
                      str(tmp_path / "x.npz"))
    assert rc == 2 and "--nodes wants at most 64 node ids from 0 to 65535" in err and "Traceback" not in err


# -- Ctrl-C ------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def long_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("logs") / "standby.uwblog"
    simulate(parse_script("standby:60"), path, SimOptions(seed=4))
    return path


@pytest.mark.parametrize("after_s", [0.0, 0.02, 0.05])
def test_a_second_ctrl_c_as_a_replay_ends(long_log: Path, after_s: float) -> None:
    """The first Ctrl-C stops a paced replay (the robots made safe, the summary printed); a
    second one while the command ends (printing, the loop's and the interpreter's teardown)
    killed the process by SIGINT (exit -2) or printed a traceback. It exits 0 or 130 now, with
    no traceback. (``after_s`` only places the second signal in that ending; nothing is timed.)"""
    proc = subprocess.Popen([sys.executable, "-m", "uwbposed", "--log-level", "info", "replay", str(long_log),
                             "--speed", "1"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, cwd=REPO)
    assert proc.stderr is not None
    try:
        lines = []
        for line in proc.stderr:  # the replay is under way once it logs its first posture
            lines.append(line)
            if "posture" in line:
                break
        proc.send_signal(signal.SIGINT)
        for line in proc.stderr:
            lines.append(line)
            if '"summary"' in line:
                break
        if after_s:
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(after_s)
        with contextlib.suppress(ProcessLookupError):
            proc.send_signal(signal.SIGINT)
        _, rest = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    err = "".join(lines) + rest
    assert proc.returncode in (0, EX_INTERRUPTED), err[-2000:]
    assert "Traceback" not in err and "KeyboardInterrupt" not in err


@pytest.mark.parametrize("value", ["nan", "inf", "-1", "fast"])
def test_replay_speed_is_a_finite_number_in_range(log: Path, value: str) -> None:
    rc, _, err = _cli("replay", str(log), "--no-model", "--speed", value)
    assert rc == 2 and "Traceback" not in err  # argparse's usage error: the usage, then one line
    assert err.strip().splitlines()[-1].startswith("uwbposed replay: error: argument --speed: ")
