"""The ONNX ops each model family the project trains exports, against the daemon's allowlist.

Simulated recordings of three wearers (``uwbposed simulate --enrollment``), then ``uwbposed
train`` of every registry model (knn, svm, mlp, ours and the -paper ones) and ``uwbposed enroll``
on top of two of them, each through the real command line; for each file, the (domain, op) of
every node (subgraphs included, uwbposed.onnxgraph) and whether the daemon's check passes it.
An SVM without calibrated probabilities (what ``evaluate`` folds export) is added in-process.

    .venv/bin/python benchmarks/model_ops.py

Prints one line per model and, last, the ops exported by any of them that the allowlist lacks
(none) and the allowed ops none of them uses.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
from pathlib import Path

from uwbposed.onnxgraph import ALLOWED_OPS, SCAN, nodes, refusal
from uwbposed.training.models import REGISTRY

UWBPOSED = [sys.executable, "-m", "uwbposed"]


def _run(*argv: str) -> None:
    subprocess.run([*UWBPOSED, *argv], check=True, capture_output=True, text=True)


def _svm_uncalibrated(tmp: Path, data: Path) -> Path:
    from uwbposed.training import export, models
    from uwbposed.training.train import load_data

    ds, _ = load_data(str(data))
    fitted = models.fit("svm-paper", ds, models.FitOptions(probabilities=False))
    F, _ = models.features(ds, fitted.spec)
    onx = export.to_onnx(fitted.estimator, F.shape[1])
    return export.save(onx, tmp / "svm-uncalibrated.onnx", force=True)


def main() -> int:
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        rec = tmp / "rec"
        for i, (wearer, body) in enumerate((("ann", "person1"), ("ben", "person2"), ("cat", "person3"))):
            _run("simulate", "--enrollment", "4", "--wearer", wearer, "--body", body, "--seed", str(i),
                 "--output", str(rec / wearer))
        files: list[Path] = []
        for name in REGISTRY:
            out = tmp / f"{name}.onnx"
            _run("train", "--data", str(rec), "--model", name, "--no-lowo", "--quick", "--output", str(out))
            files.append(out)
        for base in ("ours", "knn"):
            out = tmp / f"enrolled-{base}.onnx"
            _run("enroll", "--base", str(tmp / f"{base}.onnx"), "--wearer", "zoe", "--output", str(out),
                 *map(str, sorted((rec / "ben").glob("*.uwblog"))))
            files.append(out)
        files.append(_svm_uncalibrated(tmp, rec))
        used: set[tuple[str, str]] = set()
        for path in files:
            data = path.read_bytes()
            found, _, _ = nodes(data)
            ops = sorted({n.op for n in found})
            used.update(ops)
            why = refusal(data)
            print(f"{path.stem:>22}: {'passes' if why is None else 'REFUSED: ' + why}; "
                  + ", ".join(f"{dom + '.' if dom else ''}{op}" for dom, op in ops))
        missing = sorted(used - ALLOWED_OPS - {SCAN})
        unused = sorted(ALLOWED_OPS - used)
        print(json.dumps({"models": len(files), "ops_not_allowed": missing, "allowed_but_unused": unused}))
        return 1 if missing else 0


if __name__ == "__main__":
    raise SystemExit(main())
