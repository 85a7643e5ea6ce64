"""Training and evaluation on synthetic data: tuning helpers, the CLI, the report."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tests.test_model import synthetic_dataset
from uwbposed.cli import main
from uwbposed.model import PostureModel
from uwbposed.training import evaluate, models, report
from uwbposed.training.evaluate import present_classes
from uwbposed.training.train import load_data
from uwbposed.types import POSTURES
from uwbposed.uwblog import UwblogWriter


def test_knn_votes_match_scikit_learn() -> None:
    from sklearn.neighbors import KNeighborsClassifier

    rng = np.random.default_rng(1)
    X, y = rng.normal(size=(300, 4)), rng.integers(0, 5, 300)
    Q = rng.normal(size=(80, 4))
    nn = KNeighborsClassifier(n_neighbors=9, metric="manhattan").fit(X, y)
    votes = models.knn_votes(y[nn.kneighbors(Q, return_distance=False)], [1, 3, 5, 9], 5)
    for k in (1, 3, 5, 9):
        ref = KNeighborsClassifier(n_neighbors=k, metric="manhattan").fit(X, y).predict(Q)
        assert np.array_equal(votes[k], ref)


def test_elbow() -> None:
    ks = [1, 2, 3, 5, 10, 20]
    assert ks[models.elbow(ks, [0.5, 0.3, 0.2, 0.18, 0.17, 0.165])] == 3
    # Error that only grows has no elbow: the minimum wins.
    assert models.elbow(ks, [0.1, 0.2, 0.3, 0.4, 0.5, 0.6]) == 0


def test_noise_and_strides_keep_labels() -> None:
    ds = synthetic_dataset(frames=30)
    noisy = evaluate.add_noise(ds, 0.1, np.random.default_rng(0))
    assert np.abs(noisy.X - ds.X).max() <= 0.1 + 1e-6 and np.array_equal(noisy.y, ds.y)
    assert evaluate.add_noise(ds, 0.0, np.random.default_rng(0)) is ds
    sub = evaluate.block_stride(ds, 3, block=5)
    assert 0.25 < len(sub.X) / len(ds.X) < 0.45
    assert set(sub.y.tolist()) == set(ds.y.tolist())


def test_present_classes_remaps() -> None:
    ds = synthetic_dataset(frames=5)
    part = present_classes(ds.subset(np.isin(ds.y, [2, 5])))
    assert part.classes == ("down", "left") and set(part.y.tolist()) == {0, 1}


def test_evaluate_report(tmp_path: Path) -> None:
    ds = synthetic_dataset(wearers=("a", "b", "c"), frames=20).select_nodes((2, 3, 4))
    paper = evaluate.EvalConfig(models=("ours", "svm-paper"), paper_config=True)
    assert paper.main_models == ["ours", "svm-paper", "knn-paper", "mlp-paper"]
    cfg = evaluate.EvalConfig(models=("knn", "svm", "knn-paper"), quick=True, n_jobs=1)
    results = evaluate.evaluate(ds, cfg)
    lowo = results["lowo"]
    assert set(lowo) == {"knn", "svm", "knn-paper"}
    for r in lowo.values():
        assert set(r["fold_accuracy"]) == {"a", "b", "c"}
        assert np.asarray(r["confusion"]).sum() == len(ds.X)
        assert set(r["per_class"]) == set(POSTURES)
        assert 0 <= r["worst_accuracy"] <= r["mean_accuracy"] <= 1
    assert "chosen_k" in lowo["knn"]["folds"][0]["params"]["tuning"]
    assert set(results["noise"]["results"]["svm"]) == {"train", "test", "both"}
    assert set(results["ablation"]["knn"]) == {"3", "2"}
    assert len(results["ablation"]["knn"]["2"]["subsets"]) == 3
    assert results["latency"]["svm"]["onnx_agreement"] >= 0.999
    results["meta"]["command"] = "uwbposed evaluate (test)"
    path = report.write_report(results, tmp_path / "rep")
    text = path.read_text()
    assert "| knn-paper |" in text and "## Noise" in text and "## Fewer nodes" in text
    for png in (
        "folds.png",
        "confusion_svm.png",
        "per_class_f1.png",
        "ablation.png",
        "latency.png",
        "noise.png",
        "knn_elbow.png",
    ):
        assert (tmp_path / "rep" / png).stat().st_size > 1000
    assert json.loads((tmp_path / "rep" / "results.json").read_text())["meta"]["wearers"] == ["a", "b", "c"]


def write_labelled_log(path: Path, posture: str, wearer: str, centre: float, seconds: float = 3.0) -> None:
    """A .uwblog of TIERS listener lines for nodes 2,3,4 (every pair ~13 Hz)."""
    with UwblogWriter(path, {"label": posture, "wearer": wearer}) as w:
        t = 1_700_000_000.0
        k = 0
        while t < 1_700_000_000.0 + seconds:
            for a, b in ((2, 3), (2, 4), (3, 4)):
                d = centre + 0.1 * a + 0.05 * b + 0.01 * (k % 4)
                w.write(t, f"{b};{a};{d:.2f};{d:.2f};0.00;0.00")
                t += 0.025
            k += 1


def test_cli_import_train_evaluate(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    logs = tmp_path / "logs"
    logs.mkdir()
    for wi, wearer in enumerate(("ann", "ben")):
        for pi, posture in enumerate(("standby", "up", "land")):
            write_labelled_log(logs / f"{wearer}-{posture}.uwblog", posture, wearer, 0.5 + 0.6 * pi + 0.02 * wi)
    npz = tmp_path / "ds.npz"
    assert main(["dataset", "import", str(logs), "--output", str(npz), "--nodes", "2,3,4"]) == 0
    ds, source = load_data(npz)
    assert ds.nodes == (2, 3, 4) and ds.wearers == ["ann", "ben"] and "ds.npz" in source

    out = tmp_path / "m" / "model.onnx"
    assert main(["train", "--data", str(logs), "--nodes", "2,3,4", "--model", "svm-paper", "--output", str(out)]) == 0
    info = PostureModel.load(out).info
    # Only the postures in the data: the model can produce exactly those.
    assert info.classes == ("standby", "up", "land") and info.nodes == (2, 3, 4)
    assert "labelled .uwblog" in info.metadata["uwbposed.source"]
    assert out.with_suffix(".md").is_file() and out.with_suffix(".json").is_file()

    rep = tmp_path / "rep"
    argv = ["evaluate", "--data", str(npz), "--output", str(rep), "--models", "knn-paper", "--quick"]
    assert main([*argv, "--no-noise", "--no-ablation", "--jobs", "1"]) == 0
    assert "| knn-paper |" in capsys.readouterr().out
    assert (rep / "report.md").is_file()


def test_cli_errors_are_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["train", "--data", str(tmp_path / "missing"), "--output", str(tmp_path / "m.onnx")]) == 65
    err = capsys.readouterr().err
    assert "no such file or folder" in err and "Traceback" not in err
    assert main(["evaluate", "--data", str(tmp_path / "missing"), "--models", "nope"]) == 65
    assert "unknown model 'nope'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["train", "--data", "x", "--nodes", "2"])
