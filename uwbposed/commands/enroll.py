"""``uwbposed enroll``: adapt a posture model to a new wearer; ``uwbposed evaluate-enrollment``.

Two ways in:

- from labelled recordings: ``uwbposed enroll --base MODEL --output MODEL RECORDING...``
  (one ``.uwblog`` per posture, as ``uwbposed record --label`` writes them);
- a guided session on the live port: ``uwbposed enroll --port DEV --wearer NAME --output MODEL``
  walks the wearer through every posture of the model (:mod:`uwbposed.commands.session`:
  countdown, progress bar, a check that the link delivered complete frames, re-record on
  request), saves the recordings beside the model (``<output-stem>-recordings/<posture>.uwblog``),
  then enrolls from them.

The enrolled model's classes are the recordings' labels. The method itself is in
:mod:`uwbposed.training.enrollment`.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path
from typing import Any, TextIO

from uwbposed import outputs
from uwbposed.commands.session import LineInput, Session, SessionOptions, Take, ids, run_session
from uwbposed.exits import EX_CANTCREAT, EX_DATAERR, EX_NOINPUT, EX_USAGE, exit_code, report
from uwbposed.outputs import OutputError
from uwbposed.types import check_wearer_name

# ---- enrolling from recordings ------------------------------------------------------------------


def _read_recordings(paths: Sequence[Path], fmt: str | None = None) -> tuple[list[Any], set[str]]:
    """The recordings and the wearer names their headers give. Raises UwblogError or OSError
    for a file that cannot be read, ValueError naming every file without a posture label."""
    from uwbposed.training.bags import read_uwblog_recording
    from uwbposed.uwblog import UwblogError, open_uwblog

    recordings, wearers, unlabelled = [], set(), []
    for p in paths:
        header = open_uwblog(p).header
        if header.get("wearer"):
            wearers.add(header["wearer"])
        try:
            recordings.append(read_uwblog_recording(p, wearer=header.get("wearer") or "wearer", fmt=fmt))
        except UwblogError:
            raise
        except ValueError as e:  # no label, or a label that cannot be a class name
            unlabelled.append(str(e))
    if unlabelled:
        raise ValueError("cannot enroll:\n  " + "\n  ".join(unlabelled))
    return recordings, wearers


def enroll_from_files(base: Path | None, paths: Sequence[Path], output: Path, wearer: str | None, out: TextIO,
                      fmt: str | None = None, accept_poor: bool = False, port: str | None = None,
                      force: bool = False) -> int:
    """``fmt``: the recordings' line format; ``port``: the listener's device, for the command that
    records a posture again."""
    from uwbposed.model import ModelError
    from uwbposed.training.enrollment import EnrollError, PoorEnrollment, enroll
    from uwbposed.uwblog import UwblogError

    missing = [str(p) for p in paths if not p.is_file()]
    if missing:
        print(f"error: no such recording: {', '.join(missing)}", file=out)
        return EX_NOINPUT
    try:
        recordings, named = _read_recordings(paths, fmt)
    except UwblogError as e:
        return report(e, out)
    except ValueError as e:  # no label, or a label that cannot be a class name
        print(f"error: {e}", file=out)
        return EX_DATAERR
    except OSError as e:
        print(f"error: {e}", file=out)
        return EX_NOINPUT
    if wearer is None:
        if len(named) != 1:
            found = f"the recordings name {', '.join(sorted(named))}" if named else "the recordings name none"
            print(f"error: name the wearer with --wearer ({found})", file=out)
            return EX_USAGE
        wearer = named.pop()
        try:
            check_wearer_name(wearer)
        except ValueError as e:
            print(f"error: the recordings' # wearer: header: {e}; name the wearer with --wearer", file=out)
            return EX_DATAERR
    for r in recordings:
        r.wearer = wearer
    try:
        res = enroll(base, recordings, output, wearer, accept_poor=accept_poor, force=force)
    except OutputError as e:
        print(f"error: --output {e}", file=out)
        return EX_CANTCREAT
    except ModelError as e:
        print(f"error: base model: {e}", file=out)
        return exit_code(e)
    except PoorEnrollment as e:
        print(f"error: {e}", file=out)
        print(redo_hint(e.redo, recordings, wearer, port), file=out)
        return exit_code(e)
    except EnrollError as e:
        return report(e, out)
    f = res.figures
    frames = ", ".join(f"{k} {v}" for k, v in f["frames"].items())
    check = f.get("self_check_accuracy")
    print(f"enrolled {wearer}: {sum(f['frames'].values())} frames ({frames})", file=out)
    if check is not None:
        print(
            f"self-check (fit on the first 2/3 of each recording, tested on the last 1/3): accuracy {check:.3f}",
            file=out,
        )
    if left_out := [c for c in res.base_classes if c not in res.classes]:
        print(f"note: no recording of the base model's {', '.join(left_out)}: the enrolled model does not know "
              f"{'it' if len(left_out) == 1 else 'them'}", file=out)
    if new := [c for c in res.classes if c not in res.base_classes]:
        one = len(new) == 1
        print(f"note: {', '.join(new)} (not the base model's) {'is a class' if one else 'are classes'} of the "
              f"enrolled model; map {'it' if one else 'them'} in a robot's mapping:", file=out)
    print(f"wrote {res.path} in {res.wall_s:.2f} s; run it with `model: {res.path}` in the config", file=out)
    return 0


def redo_hint(redo: Sequence[str], recordings: Sequence[Any], wearer: str, port: str | None) -> str:
    """What the wearer does about a poor enrollment: record the named postures again, each held
    still for the whole take and unlike the others, and enroll again (or write it anyway)."""
    files: dict[str, Path] = {}
    for r in recordings:
        files.setdefault(r.label, Path(r.source))
    first = redo[0] if redo else "POSTURE"
    target = files.get(first) or Path(f"{first}.uwblog")
    record = (f"uwbposed record --port {port or 'DEV'} --label {first} --wearer {wearer} --duration 3 "
              f"--output {target}")
    return (f"redo: {', '.join(redo)}: hold each still for the whole take, unlike the others (the guided "
            f"session re-records one on request); e.g. `{record}`, then enroll again from the recordings; "
            "--accept-poor writes the model anyway")


async def guided(args: argparse.Namespace, inp: LineInput, out: TextIO) -> int:
    """The guided session (:mod:`uwbposed.commands.session`) through the base model's classes,
    one take each, into ``<output-stem>-recordings/<posture>.uwblog``; then enroll from them."""
    from uwbposed.commands.record import open_serial
    from uwbposed.model import ModelError, PostureModel

    try:
        info = PostureModel.load(args.base).info
    except ModelError as e:
        print(f"error: base model: {e}", file=out)
        return exit_code(e)
    folder = recordings_dir(args.output)
    try:  # the session replaces a take of its own, never a recording that was there before it
        for c in info.classes:
            outputs.check(folder / f"{c}.uwblog", getattr(args, "force", False))
    except OutputError as e:
        print(f"error: {e}", file=out)
        return EX_CANTCREAT
    opened = await open_serial(args, out)
    if isinstance(opened, int):
        return opened
    port, clock = opened
    session = Session(port, info.nodes, info.spec.rate_hz, SessionOptions(args.wearer, args.seconds, args.countdown),
                      inp, out, clock, args.port, what="enrollment", recorded_by="uwbposed enroll")
    intro = (f"enrolling {args.wearer}: {len(info.classes)} postures, {args.seconds:g} s each "
             f"(model {info.path.name}, nodes {ids(info.nodes)})")
    saved = await run_session(session, [Take(c, folder / f"{c}.uwblog") for c in info.classes], intro)
    if isinstance(saved, int):
        return saved
    print(f"\nsaved {len(saved)} recordings in {folder}/", file=out)
    return enroll_from_files(args.base, saved, args.output, args.wearer, out, accept_poor=args.accept_poor,
                             port=args.port, force=getattr(args, "force", False))


def recordings_dir(output: Path) -> Path:
    """Where a guided enrollment keeps its recordings: beside the model, ``<stem>-recordings/``."""
    return output.with_name(output.stem + "-recordings")
