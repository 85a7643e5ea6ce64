"""``uwbposed model info``: what a model file is (:func:`uwbposed.model.describe`)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from uwbposed.cli.common import examples


def add_commands(sub: Any) -> None:
    p = sub.add_parser("model", help="what a model file is: its contract, provenance and figures",
                       epilog=examples("uwbposed model info", "uwbposed model info models/alice.onnx --json"))
    cmds = p.add_subparsers(dest="model_command", required=True, metavar="COMMAND")
    info = cmds.add_parser(
        "info", help="a model's classes, nodes and pair order, features, training wearers and source, "
                     "figures, size and sha256",
        description="Load a model as the daemon would (onnxruntime; its uwbposed metadata checked) and say "
                    "what it is. Its accuracy figures are leave-one-wearer-out, made when it was trained.",
        epilog=examples("uwbposed model info", "uwbposed model info models/alice.onnx",
                        "uwbposed model info --json | jq .sha256"))
    info.add_argument("file", nargs="?", type=Path, default=None, metavar="FILE",
                      help="the .onnx (default: the bundled model)")
    info.add_argument("--json", action="store_true", help="print it as one JSON object")
    info.set_defaults(func=cmd_model_info)


def cmd_model_info(args: argparse.Namespace) -> int:
    from uwbposed.model import PostureModel, describe

    d = describe(PostureModel.load(args.file).info)  # ModelNotFound, ModelError: their exit codes
    if args.json:
        print(json.dumps(d, indent=2))
    else:
        print("\n".join(f"{k:<{WIDTH}}  {v}" for k, v in text_lines(d)))
    return 0


WIDTH = 17


def text_lines(d: dict[str, Any]) -> list[tuple[str, str]]:
    """``uwbposed model info``'s lines: (what, value)."""
    f = d["features"]
    out = [
        ("file", d["path"]),
        ("size", f"{d['bytes']:,} bytes"),
        ("sha256", d["sha256"]),
        ("classes", f"{', '.join(d['classes'])} ({len(d['classes'])})"),
        ("nodes", ",".join(map(str, d["nodes"]))),
        ("pairs (in order)", " ".join(d["pairs"])),
        ("features", f"{f['name']} v{f['version']}: {f['n_features']} from a window of {f['window_frames']} "
                     f"frame(s) ({f['window_s']:g} s at {f['rate_hz']:g} Hz)"),
        ("estimator", d["estimator"] or "(not recorded)"),
        ("created", d["created"] or "(not recorded)"),
        ("training wearers", ", ".join(d["training_wearers"] or []) or "(not recorded)"),
        ("source", d["source"] or "(not recorded)"),
    ]
    floors = d["body_floor_m"]
    out.append(("body floors", " ".join(f"{p} {f:.2f}" for p, f in floors.items() if f) + " m"
                if floors and any(floors.values()) else "(none: every frame is read)"))
    if d["wearer"]:
        out.append(("enrolled for", d["wearer"]))
    lowo = d["leave_one_wearer_out"]
    if lowo and "mean_accuracy" in lowo:
        folds = ", ".join(f"{w} {a:.3f}" for w, a in sorted(lowo.get("fold_accuracy", {}).items()))
        balanced = lowo.get("mean_balanced_accuracy")
        out.append(("accuracy (LOWO)", f"mean {lowo['mean_accuracy']:.3f}"
                    + (f", balanced {balanced:.3f}" if balanced is not None else "") + (f"; {folds}" if folds else "")))
    else:
        out.append(("accuracy (LOWO)", f"(not measured: {_why_no_lowo(d)})"))
    if d["card"]:
        out.append(("model card", d["card"]))
    enrollment = d["enrollment"]
    if enrollment:
        frames = enrollment.get("frames", {})
        check = enrollment.get("self_check_accuracy")
        out.append(("enrollment", f"{enrollment.get('method', '?')}: {sum(frames.values())} frames"
                    + (f", self-check accuracy {check:.3f}" if check is not None else "")))
    return out


def _why_no_lowo(d: dict[str, Any]) -> str:
    """Why a model has no leave-one-wearer-out figures, as far as its metadata tells."""
    if d["enrollment"] or d["wearer"]:
        return "an enrolled model, of one wearer: see its self-check below"
    wearers = d["training_wearers"]
    if not isinstance(wearers, list):
        return "the model does not say why"
    if len(wearers) < 2:
        return f"trained on {'one wearer' if wearers else 'no named wearer'}; it takes two or more"
    return "trained with --no-lowo"
