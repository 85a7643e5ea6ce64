"""``uwbposed collect``: record a vocabulary of one's own, guided, posture by posture.

``uwbposed collect --postures standby,climb,land --seconds 5 --takes 2 --port DEV --wearer ann
--output rec/`` walks the wearer through each posture in turn, ``takes`` rounds of them (each
round in the order given, so no posture is recorded twice in a row), with the guided session of
:mod:`uwbposed.commands.session` (countdown, progress bar, link check, re-record on request).
Each take is ``<output>/<wearer>/<posture>-<n>.uwblog``, labelled (``# label:``, ``# wearer:``);
``n`` goes on after the takes already there, so collecting again adds takes. ``uwbposed train
--data <output>`` then trains on every wearer's takes (docs/vocabulary.md).
"""

from __future__ import annotations

import argparse
import re
from collections.abc import Sequence
from pathlib import Path
from typing import TextIO

from uwbposed.commands.session import LineInput, Session, SessionOptions, Take, ids, run_session
from uwbposed.exits import EX_USAGE
from uwbposed.types import check_class_name, check_wearer_name


def parse_postures(text: str) -> tuple[str, ...]:
    """``"standby,climb,land"`` -> the names; ValueError naming a bad or repeated one."""
    names = tuple(n.strip() for n in text.split(",") if n.strip())
    if not names:
        raise ValueError("name at least one posture, e.g. --postures standby,climb,land")
    for n in names:
        check_class_name(n)
    if twice := sorted({n for n in names if names.count(n) > 1}):
        raise ValueError(f"posture(s) {', '.join(twice)} named twice")
    return names


def check_wearer(name: str) -> str:
    """A wearer's name, which names their folder of recordings (types.check_wearer_name)."""
    return check_wearer_name(name)


def plan(folder: Path, postures: Sequence[str], takes: int) -> list[Take]:
    """Every take, round by round: each posture's next free file ``<posture>-<n>.uwblog``."""
    first = {p: 1 + max((int(m[1]) for f in folder.glob(f"{p}-*.uwblog")
                         if (m := re.fullmatch(rf"{re.escape(p)}-(\d+)\.uwblog", f.name))), default=0)
             for p in postures}
    return [Take(p, folder / f"{p}-{first[p] + k}.uwblog", k + 1, takes) for k in range(takes) for p in postures]


async def collect(args: argparse.Namespace, inp: LineInput, out: TextIO) -> int:
    from uwbposed.commands.record import open_serial

    try:
        postures = parse_postures(args.postures)
        wearer = check_wearer(args.wearer)
    except ValueError as e:
        print(f"error: {e}", file=out)
        return EX_USAGE
    folder = args.output / wearer
    takes = plan(folder, postures, args.takes)
    opened = await open_serial(args, out)
    if isinstance(opened, int):
        return opened
    port, clock = opened
    session = Session(port, args.nodes, args.rate, SessionOptions(wearer, args.seconds, args.countdown), inp, out,
                      clock, args.port, what="collection", recorded_by="uwbposed collect")
    rounds = f", {args.takes} takes of each" if args.takes > 1 else ""
    intro = (f"collecting {wearer}: {len(postures)} postures ({', '.join(postures)}), {args.seconds:g} s each"
             f"{rounds} (nodes {ids(args.nodes)})")
    saved = await run_session(session, takes, intro)
    if isinstance(saved, int):
        return saved
    print(f"\nsaved {len(saved)} labelled recordings in {folder}/", file=out)
    print(f"next: uwbposed train --data {args.output} --output my-postures.onnx  (docs/vocabulary.md)", file=out)
    return 0
