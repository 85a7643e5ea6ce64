"""The exit code of every command on the same refusals, as a Markdown table (docs/exit-codes.md).

    python scripts/exit_codes.py                 # this checkout, through the installed uwbposed
    python scripts/exit_codes.py --source DIR    # another checkout's package (DIR/uwbposed) instead

Each row is one refusal given to one command, run as ``python -m uwbposed`` in a scratch folder;
nothing is opened that is there (the serial ports and the control socket named do not exist).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

MISSING_PORT = "/dev/uwbposed-exit-codes-none"


def cases(d: Path) -> list[tuple[str, list[str]]]:
    (d / "bad.onnx").write_bytes(b"not onnx")
    (d / "not.uwblog").write_text("hello\n", encoding="utf-8")
    (d / "rec.uwblog").write_text("# uwbposed-log 1\n# label: up\n1.000000\t3;2;1.55;1.55;0.00;0.00\n",
                                  encoding="utf-8")

    def config(name: str, text: dict[str, object]) -> str:
        (d / name).write_text(json.dumps(text), encoding="utf-8")
        return str(d / name)

    serial = {"serial": {"port": MISSING_PORT}}
    unknown = config("unknown.yaml", {"source": serial, "colour": "red"})
    bad_model = config("bad-model.yaml", {"source": serial, "model": str(d / "bad.onnx")})
    no_model = config("no-model.yaml", {"source": serial, "model": str(d / "none.onnx")})
    robot = config("robot.yaml", {"source": serial, "robots": [{"name": "x", "type": "hovercraft"}]})
    tello = [{"name": "t", "type": "tello", "host": "127.0.0.1", "port": 9}]
    flat = config("flat.yaml", {"source": {"replay": str(d / "rec.uwblog")}, "robots": tello})
    robots = config("robots.yaml", {"robots": tello})
    rec = str(d / "rec.uwblog")
    return [
        ("an unknown config key", ["check-config", "--config", unknown]),
        ("an unknown config key", ["run", "--config", unknown]),
        ("an unknown config key", ["replay", rec, "--config", unknown]),
        ("no such config file", ["run", "--config", str(d / "none.yaml")]),
        ("an unknown robot type", ["run", "--config", robot]),
        ("a model file that is not a model", ["check-config", "--config", bad_model]),
        ("a model file that is not a model", ["run", "--config", bad_model]),
        ("a model file that is not a model", ["replay", rec, "--model", str(d / "bad.onnx")]),
        ("a model file that is not a model", ["model", "info", str(d / "bad.onnx")]),
        ("a model file that is not a model", ["enroll", "--base", str(d / "bad.onnx"), "--wearer", "ann",
                                              "--output", str(d / "o.onnx"), rec]),
        ("no such model file", ["run", "--config", no_model]),
        ("no such model file", ["replay", rec, "--model", str(d / "none.onnx")]),
        ("no such model file", ["model", "info", str(d / "none.onnx")]),
        ("no such model file", ["enroll", "--base", str(d / "none.onnx"), "--wearer", "ann", "--output",
                                str(d / "o.onnx"), rec]),
        ("a replay flat out to a Tello", ["run", "--config", flat]),
        ("a replay flat out to a Tello", ["replay", rec, "--config", robots, "--speed", "0"]),
        ("a file that is no .uwblog", ["replay", str(d / "not.uwblog")]),
        ("a file that is no .uwblog", ["enroll", "--wearer", "ann", "--output", str(d / "o.onnx"),
                                       str(d / "not.uwblog")]),
        ("no such recording", ["replay", str(d / "none.uwblog")]),
        ("a --gate-port that is no device path", ["record", "--port", MISSING_PORT, "--gate-port", "x",
                                                  "--output", str(d / "r.uwblog"), "--duration", "1"]),
        ("a serial port that is not there", ["record", "--port", MISSING_PORT, "--output", str(d / "r.uwblog"),
                                             "--duration", "1"]),
        ("no daemon to talk to", ["ctl", "status", "--socket", str(d / "none.sock")]),
    ]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--source", type=Path, default=None, help="a checkout whose uwbposed/ to run instead")
    args = ap.parse_args()
    env = dict(os.environ)
    if args.source is not None:
        env["PYTHONPATH"] = str(args.source.resolve()) + os.pathsep + env.get("PYTHONPATH", "")
    print("| refusal | command | exit |")
    print("|---|---|---:|")
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        for what, argv in cases(d):
            r = subprocess.run([sys.executable, "-m", "uwbposed", *argv], cwd=d, env=env, capture_output=True,
                               text=True, timeout=120, check=False, stdin=subprocess.DEVNULL)
            shown = " ".join(a.replace(tmp, ".") for a in argv[:4])
            print(f"| {what} | `uwbposed {shown}{' …' if len(argv) > 4 else ''}` | {r.returncode} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
