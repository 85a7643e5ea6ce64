"""The training subcommands of ``uwbposed``: ``dataset import``, ``train``, ``evaluate``."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from uwbposed.cli.common import DATA_HELP, add_force, examples, rate_hz, recorded_command, require_extra
from uwbposed.exits import EX_CANTCREAT, EX_DATAERR, exit_code
from uwbposed.frames import DEFAULT_RATE_HZ
from uwbposed.outputs import OutputError, check
from uwbposed.types import MAX_NODES, NODE_ID_MAX


def _nodes(text: str) -> tuple[int, ...]:
    try:
        nodes = tuple(sorted({int(x) for x in text.split(",") if x.strip()}))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--nodes wants comma-separated node ids, not {text!r}") from None
    if len(nodes) < 2:
        raise argparse.ArgumentTypeError("--nodes needs at least two node ids")
    if len(nodes) > MAX_NODES or not all(0 <= n <= NODE_ID_MAX for n in nodes):
        raise argparse.ArgumentTypeError(f"--nodes wants at most {MAX_NODES} node ids from 0 to {NODE_ID_MAX}")
    return nodes


def _err(msg: str) -> None:
    print(f"uwbposed: {msg}", file=sys.stderr)


def _command_line() -> str:
    return recorded_command()


def cmd_dataset_import(args: argparse.Namespace) -> int:
    from uwbposed.training.bags import iter_dataset_dir, read_uwblog_recording
    from uwbposed.training.dataset import frames_dataset

    try:
        check(args.output, getattr(args, "force", False))
    except OutputError as exc:
        _err(str(exc))
        return EX_CANTCREAT
    try:
        recordings = []
        for src in args.paths:
            p = Path(src)
            if p.is_dir() and any(p.glob("*/*/metadata.yaml")):
                recordings += list(iter_dataset_dir(p))
            elif p.is_dir():
                logs = sorted(p.rglob("*.uwblog"))
                if not logs:
                    raise FileNotFoundError(f"{p}: no <wearer>/<posture>/ bags and no .uwblog files")
                recordings += [read_uwblog_recording(f, fmt=args.format) for f in logs]
            elif p.is_file():
                recordings.append(read_uwblog_recording(p, fmt=args.format))
            else:
                raise FileNotFoundError(f"{p}: no such file or folder")
        ds = frames_dataset(recordings, args.nodes, args.rate)
    except (OSError, ValueError) as exc:
        _err(str(exc))
        return EX_DATAERR
    out = Path(args.output)
    out.parent.mkdir(parents=True, exist_ok=True)
    try:
        ds.save(out, force=getattr(args, "force", False))
    except OSError as exc:
        _err(str(exc) if isinstance(exc, OutputError) else f"{out}: {exc.strerror or exc}")
        return EX_CANTCREAT
    samples = sum(len(r.samples) for r in recordings)
    print(
        f"{len(recordings)} recordings, {samples} samples -> {len(ds.X)} frames of {len(ds.pairs)} pairs "
        f"(wearers {', '.join(ds.wearers)}) -> {out}"
    )
    return 0


def cmd_train(args: argparse.Namespace) -> int:
    require_extra("train", "train")
    from uwbposed.training import train

    try:
        ds, source = train.load_data(args.data, args.nodes, args.rate, args.format)
        evaluation = json.loads(Path(args.report).read_text()) if args.report else None
        result = train.train(
            ds,
            args.model,
            args.output,
            source=args.source or source,
            seed=args.seed,
            lowo=not args.no_lowo,
            quick=args.quick,
            force=args.force,
        )
    except OutputError as exc:
        _err(str(exc))
        return EX_CANTCREAT
    except train.TrainError as exc:
        _err(str(exc))
        return exit_code(exc)
    except (OSError, ValueError) as exc:
        _err(str(exc))
        return EX_DATAERR
    from uwbposed.training.report import write_model_card

    # Rewritten with the command that made it (and the benchmark, if given).
    write_model_card(result.path, result.card | {"command": _command_line()}, evaluation, force=True)
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    require_extra("train", "evaluate")
    from uwbposed.training import evaluate, models, report, train

    names = tuple(m.strip() for m in args.models.split(",") if m.strip())
    cfg = evaluate.EvalConfig(
        models=names,
        quick=args.quick,
        paper_config=args.paper_config,
        seed=args.seed,
        noise=not args.no_noise,
        ablation=not args.no_ablation,
        latency=not args.no_latency,
        n_jobs=args.jobs,
        chain=not args.no_chain,
        chain_orders=args.chain_orders,
    )
    try:
        for name in ("report.md", "results.json"):  # before the hours of work, not after
            check(Path(args.output) / name, args.force)
    except OutputError as exc:
        _err(str(exc))
        return EX_CANTCREAT
    try:
        for name in names:
            models.get(name)
        ds, source = train.load_data(args.data, args.nodes, args.rate, args.format)
        results = evaluate.evaluate(ds, cfg, log=lambda s: print(s, file=sys.stderr))
    except (OSError, ValueError) as exc:
        _err(str(exc))
        return EX_DATAERR
    results["meta"]["command"] = _command_line()
    results["meta"]["source"] = source
    try:
        path = report.write_report(results, args.output, force=args.force)
    except OSError as exc:
        _err(str(exc) if isinstance(exc, OutputError) else f"{args.output}: {exc.strerror or exc}")
        return EX_CANTCREAT
    print(report.headline_table(results))
    print(f"report: {path}")
    return 0


def add_commands(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``dataset``, ``train`` and ``evaluate`` to the ``uwbposed`` command line."""
    from uwbposed.training.dataset import BODY_NODES
    from uwbposed.training.models import REGISTRY

    body = ",".join(map(str, BODY_NODES))

    ds = sub.add_parser("dataset", help="build training datasets",
                        epilog=examples("uwbposed dataset import UWB-based-posture-recognition -o frames.npz"))
    ds_sub = ds.add_subparsers(dest="dataset_command", required=True, metavar="COMMAND")
    imp = ds_sub.add_parser(
        "import",
        help="ROS 2 bags (<wearer>/<posture>/) or labelled .uwblog files -> frames .npz",
        description="Read ROS 2 bags of sensor_msgs/Range (<wearer>/<posture>/ folders) or labelled .uwblog "
                    "files and write their frames, as the daemon assembles them, to one .npz. " + DATA_HELP,
        epilog=examples("uwbposed dataset import UWB-based-posture-recognition -o frames.npz",
                        "uwbposed dataset import rec/ --nodes 2,3,4,5,6 -o mine.npz"),
    )
    imp.add_argument("paths", nargs="+", metavar="PATH", help="bag dataset folder, .uwblog file or folder")
    imp.add_argument("--output", "-o", required=True, help="the .npz to write")
    imp.add_argument("--nodes", type=_nodes, default=BODY_NODES, help=f"node ids (default {body})")
    imp.add_argument("--rate", type=rate_hz, default=DEFAULT_RATE_HZ, help="frame rate in Hz (default 15)")
    imp.add_argument("--format", default=None, metavar="FORMAT",
                    help="the line format of .uwblog recordings: a uwbposed.sources plugin's name, or "
                         "'{name: NAME, option: value}' (default: each recording's # format: header, else tiers)")
    add_force(imp, "the .npz")
    imp.set_defaults(func=cmd_dataset_import)

    tr = sub.add_parser(
        "train", help="fit a model on all wearers, export ONNX and its model card",
        description="Fit a model on every wearer of the data, export it to ONNX with its contract and "
                    "leave-one-wearer-out figures as metadata, and write its model card (.json, .md) beside it. "
                    "Needs the train extra. " + DATA_HELP,
        epilog=examples("uwbposed train --data UWB-based-posture-recognition --output models/mine.onnx",
                        "uwbposed train --data frames.npz --model svm --quick --output /tmp/svm.onnx"))
    tr.add_argument("--data", required=True, help="bag dataset folder, .uwblog file/folder, or .npz")
    tr.add_argument("--output", "-o", required=True, help="the .onnx to write (its card goes beside it)")
    tr.add_argument("--model", default="ours", choices=list(REGISTRY), help="which model (default ours)")
    tr.add_argument("--nodes", type=_nodes, default=None, help=f"node ids (default {body})")
    tr.add_argument("--rate", type=rate_hz, default=DEFAULT_RATE_HZ, help="frame rate in Hz (default 15)")
    tr.add_argument("--format", default=None, metavar="FORMAT",
                    help="the line format of .uwblog recordings: a uwbposed.sources plugin's name, or "
                         "'{name: NAME, option: value}' (default: each recording's # format: header, else tiers)")
    tr.add_argument("--seed", type=int, default=0, help="random seed")
    tr.add_argument("--source", default=None,
                    help="provenance text for the metadata and card (default: what --data names)")
    tr.add_argument("--no-lowo", action="store_true", help="skip the leave-one-wearer-out figures")
    tr.add_argument("--quick", action="store_true", help="smaller tuning grids")
    tr.add_argument("--report", default=None, help="an evaluate results.json to put in the model card")
    add_force(tr, "the model and its card")
    tr.set_defaults(func=cmd_train)

    ev = sub.add_parser(
        "evaluate", help="leave-one-wearer-out benchmark with report and plots",
        description="Train each model on all wearers but one and test it on every frame of that one, for each "
                    "wearer; a report (report.md, results.json, plots) with noise, node ablation and latency. "
                    "Needs the train extra. " + DATA_HELP,
        epilog=examples("uwbposed evaluate --data UWB-based-posture-recognition --output models/evaluation "
                        "--paper-config",
                        "uwbposed evaluate --data frames.npz --models ours,svm --quick"))
    ev.add_argument("--data", required=True, help="bag dataset folder, .uwblog file/folder, or .npz")
    ev.add_argument("--output", "-o", default="reports/evaluate", help="report folder")
    ev.add_argument("--models", default="knn,svm,mlp,ours", help="comma-separated, from: " + ", ".join(REGISTRY))
    ev.add_argument(
        "--paper-config",
        action="store_true",
        help="also the dataset README's configurations (KNN k=2, SVM C=1 gamma=0.1, MLP (100,))",
    )
    ev.add_argument("--quick", action="store_true", help="fewer grid points, noise levels, latency frames")
    ev.add_argument("--nodes", type=_nodes, default=None, help=f"node ids (default {body})")
    ev.add_argument("--rate", type=rate_hz, default=DEFAULT_RATE_HZ, help="frame rate in Hz (default 15)")
    ev.add_argument("--format", default=None, metavar="FORMAT",
                    help="the line format of .uwblog recordings: a uwbposed.sources plugin's name, or "
                         "'{name: NAME, option: value}' (default: each recording's # format: header, else tiers)")
    ev.add_argument("--seed", type=int, default=0, help="random seed")
    ev.add_argument("--jobs", type=int, default=2, help="parallel worker processes (default 2)")
    ev.add_argument("--no-noise", action="store_true", help="skip the noise-robustness section")
    ev.add_argument("--no-ablation", action="store_true", help="skip the node-ablation section")
    ev.add_argument("--no-latency", action="store_true", help="skip the latency section")
    ev.add_argument("--no-chain", action="store_true", help="skip the whole-chain replays of each left-out wearer")
    ev.add_argument("--chain-orders", type=int, default=3,
                    help="replayed logs (shuffled orders) per left-out wearer in the whole chain (default 3)")
    add_force(ev, "a report in the folder")
    ev.set_defaults(func=cmd_evaluate)
