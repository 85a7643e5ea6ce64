"""The daemon's data path, synchronous and on the samples' clock:

    lines -> RangeSample -> Frame -> Prediction -> Posture -> one mailbox per robot

The ``Pipeline`` parses, assembles frames, runs the model's stream (its arming, the calibration,
the body check) and the debouncer, and hands each posture to every robot's mailbox; it logs what
the arming and the body check say. ``JsonlSink`` is ``--jsonl``. The supervisor that runs it,
with the robots and the components, is :mod:`uwbposed.service`.
"""

from __future__ import annotations

import asyncio
import functools
import json
import math
from collections import Counter
from collections.abc import Callable, Sequence
from typing import IO, Any

import structlog

from uwbposed.clock import Clock, VirtualClock, settle
from uwbposed.frames import FrameAssembler
from uwbposed.model import ModelTimeout, PostureModel
from uwbposed.posture import Debouncer
from uwbposed.robots.runner import PostureMailbox
from uwbposed.sources.base import LineFormat
from uwbposed.stance import HOW_TO_ARM, STANDBY, ArmEvent
from uwbposed.types import Frame, Line, LineBlock, Posture, Prediction, RangeSample

log = structlog.get_logger("uwbposed.service")

FrameListener = Callable[[Frame, Prediction | None, Posture | None], None]


class JsonlSink:
    """``--jsonl``: one object per frame and one per robot command, in log time.

    If the reader goes away (``--jsonl - | head``), the sink closes and calls ``on_closed``
    (the service stops: nobody is reading any more)."""

    def __init__(self, out: IO[str], on_closed: Callable[[], None] = lambda: None) -> None:
        self.out = out
        self.on_closed = on_closed
        self.closed = False  # the reader went away
        self.error: OSError | None = None  # the first write that failed (a full disk): none is tried after it

    def write(self, text: str) -> None:
        if self.closed or self.error is not None:
            return
        try:
            self.out.write(text)
        except BrokenPipeError:
            self.closed = True
            self.on_closed()
        except OSError as e:
            self.error = e

    def frame(self, frame: Frame, pairs: Sequence[tuple[int, int]], pred: Prediction | None, posture: Posture | None,
              with_model: bool) -> None:
        d: dict[str, Any] = {"t": round(frame.t, 6)}
        if with_model:
            d["label"] = pred.label if pred else None
            d["confidence"] = round(pred.confidence, 4) if pred else None
            d["posture"] = posture.state if posture else None
        else:
            d["ranges"] = {f"{a}-{b}": round(float(v), 3) for (a, b), v in zip(pairs, frame.values, strict=True)}
        self.write(json.dumps(d) + "\n")

    def command(self, t: float, robot: str, command: str) -> None:
        self.write(json.dumps({"t": round(t, 6), "robot": robot, "command": command}) + "\n")


class Pipeline:
    """Lines in, postures out to every mailbox. Synchronous work, on the samples' clock."""

    def __init__(self, fmt: LineFormat, model: PostureModel | None, nodes: tuple[int, ...],
                 rate_hz: float, stale_s: float, debouncer: Debouncer, clock: Clock, *, auto_arm: bool = True) -> None:
        self.fmt = fmt
        self.model = model
        self.stream = model.stream(auto_arm=auto_arm) if model else None
        # The operator's armings under way: each resolved with its outcome (ctl arm, the live view).
        self.arm_waiters: list[asyncio.Future[dict[str, Any]]] = []
        self.hung: str | None = None  # the model ran past its deadline (why): nothing is read since
        self.assembler = FrameAssembler(nodes, rate_hz, stale_s)
        self.debouncer = debouncer
        self.clock = clock
        self.mailboxes: list[PostureMailbox] = []
        self.listeners: list[FrameListener] = []
        self.posture: Posture | None = None
        self.last_frame_t: float | None = None
        self.postures: Counter[str] = Counter()
        self.wearer: str | None = None
        # The model's stance anchor is being taken (logged once it is: `stance_anchored`).
        self.stance_pending = self.stream is not None and self.stream.stance() is not None

    def reset(self) -> None:
        """Forget everything built from earlier samples (the source reconnected): stale ranges
        must not fill the first frames after the gap, nor old votes decide the posture."""
        self.assembler.reset()
        if self.stream is not None:
            self.stream.reset(self.last_frame_t if self.last_frame_t is not None else 0.0,
                              "the source reconnected")
            self.stance_pending = self.stream.stance() is not None
        self.debouncer.reset()

    async def feed(self, lines: Sequence[Line], read_until: float | None = None) -> None:
        """``read_until``: a live source read every line up to this time, so the frames before
        it are final and go out now (a replay's next line may still belong to them: None)."""
        frames = self.assembler.push_all(self.fmt.parse_many(lines))
        if read_until is not None:
            frames.extend(self.assembler.advance(read_until))
        await self._dispatch(frames, lines[-1].t if lines else None)

    async def feed_samples(self, samples: Sequence[RangeSample], read_until: float) -> None:
        """Live samples that are not lines (a remote wearer's ranges); every sample before
        ``read_until`` is in, so the frames before it go out now."""
        frames = self.assembler.push_all(samples)
        frames.extend(self.assembler.advance(read_until))
        await self._dispatch(frames, None)

    async def feed_block(self, block: LineBlock) -> None:
        """feed(lines) for the same lines as a LineBlock (a flat-out replay): the same frames,
        counts and clock steps, parsed and assembled by whole-array operations."""
        frames = self.assembler.push_block(self.fmt.parse_block(block))
        await self._dispatch(frames, float(block.t[-1]) if len(block.t) else None)

    async def _dispatch(self, frames: list[Frame], last_t: float | None) -> None:
        """Classify the frames and publish each on the samples' clock; ``last_t``: the time of
        the last line they came from."""
        try:
            preds: Sequence[Prediction | None] = (
                self.stream.push_many(frames) if self.stream is not None else [None] * len(frames)
            )
        except ModelTimeout as e:
            self._model_hung(str(e))
            preds = [None] * len(frames)
        body = self.stream.body if self.stream is not None else None
        votes_void: set[float] = set()  # frames where the nodes went off or came back on
        if body is not None and body.events:
            for bev in body.events:
                votes_void.add(bev.t)
                if bev.kind == "off":
                    log.warning("nodes_off_body", t=round(bev.t, 3), pairs=bev.pairs, wearer=self.wearer,
                                detail="these ranges are shorter than any body of the model's gives: the nodes "
                                       "are not worn (or not as trained); no posture is read until they are")
                else:
                    log.info("nodes_on_body", t=round(bev.t, 3), wearer=self.wearer,
                             detail="the stance is taken anew: stand in standby, feet together")
                    self.stance_pending = self.stream is not None and self.stream.stance() is not None
            body.events.clear()
        if self.stance_pending and frames and self.stream is not None:
            stance = self.stream.stance()
            if stance is not None and not stance["taking"]:
                self.stance_pending = False
                log.info("stance_anchored", anchor_m=stance["anchor_m"], wearer=self.wearer)
        arming = self.stream.arming if self.stream is not None else None
        if arming is not None and arming.events:
            self.arming_events(arming.events)
            arming.events.clear()
        clock = self.clock if isinstance(self.clock, VirtualClock) else None  # a replay's
        for frame, pred in zip(frames, preds, strict=True):
            if clock is not None and not clock.advance_nowait(frame.t):
                await clock.advance(frame.t)
            if votes_void and frame.t in votes_void:
                self.debouncer.reset()  # votes from before the nodes went off (or came on) decide nothing
            if self._publish(frame, pred):
                # Let the robots act on the new posture now: at this frame's time in a replay;
                # live, before the rest of this read's work (the woken runners go first).
                await (settle() if clock is not None else asyncio.sleep(0))
        if clock is not None and last_t is not None:
            # Not past the next frame's tick: that frame comes with a later line, and robots
            # must see it before any deadline after it, however the lines were chunked.
            await clock.advance(min(last_t, self.assembler.next_tick))

    def arming_events(self, events: Sequence[ArmEvent]) -> None:
        """Log what the arming said (and answer the operator's armings under way)."""
        for ev in events:
            if ev.kind == "armed":
                log.info("armed", t=round(ev.t, 3), how=ev.how, calibration=f"standby {ev.bias:+.2f}",
                         anchor_m=None if math.isinf(ev.anchor) else round(ev.anchor, 3), wearer=self.wearer,
                         detail="the robots follow the wearer's postures")
                self._answer({"ok": True, "armed": ev.how, "calibration": {STANDBY: ev.bias}})
            elif ev.kind == "refused":
                log.warning("arm_refused", t=round(ev.t, 3), reason=ev.reason, wearer=self.wearer)
                self._answer({"ok": False, "error": f"not armed: {ev.reason}"})
            elif ev.kind == "calibrated":
                log.info("calibrated", t=round(ev.t, 3), calibration=f"standby {ev.bias:+.2f}", wearer=self.wearer,
                         detail="more of the wearer's standby: the calibration rises to what it needs")
            elif ev.kind == "disarmed":
                log.warning("disarmed", t=round(ev.t, 3), reason=ev.reason, wearer=self.wearer,
                            detail="the robots hold their safe state until the wearer is armed again: " + HOW_TO_ARM)
            elif ev.kind == "reanchored":
                why = ("a recognised standby lies far from the stance anchor" if ev.because == "standby"
                       else "the ankles were held far closer than the stance anchor")
                log.warning("stance_reanchored", t=round(ev.t, 3), anchor_m=round(ev.anchor, 3),
                            to_m=round(ev.to or 0.0, 3), because=ev.because, wearer=self.wearer,
                            detail=f"{why}: the anchor is taken from them now")
            elif ev.kind == "waiting":
                log.warning("not_armed", t=round(ev.t, 3), waited_s=round(ev.waited_s or 0.0, 1), wearer=self.wearer,
                            detail="the robots wait until the wearer is armed: " + HOW_TO_ARM)

    def _answer(self, reply: dict[str, Any]) -> None:
        for fut in self.arm_waiters:
            if not fut.done():
                fut.set_result(reply)
        self.arm_waiters.clear()

    def _model_hung(self, error: str) -> None:
        """A run of the model passed its deadline: no posture is read from here on, and every
        robot goes to its safe state now (not stall_s after the last posture)."""
        log.error("model_hung", model=str(self.model.info.path) if self.model else None, error=error,
                  detail="no posture is read from here on; the robots are held safe")
        self.hung = error
        self.model = self.stream = None
        self.posture = None
        for mb in self.mailboxes:
            mb.expire()

    def _publish(self, frame: Frame, pred: Prediction | None) -> bool:
        """Hand the frame's posture to every robot; True if the posture state changed."""
        posture = self.debouncer.push(frame.t, pred) if self.model is not None else None
        changed = self.take(posture) if posture is not None else False
        self.last_frame_t = frame.t
        for listener in self.listeners:
            try:
                listener(frame, pred, posture)
            except Exception:  # a view or sink must never stop the robots' pipeline
                log.exception("frame_listener_failed", listener=getattr(listener, "__qualname__", repr(listener)))
                self.listeners = [x for x in self.listeners if x is not listener]
        return changed

    def take(self, posture: Posture) -> bool:
        """Hand a posture (the debouncer's, or a remote wearer's) to every robot; True if its
        state changed."""
        changed = self.posture is None or posture.state != self.posture.state
        self.posture = posture
        now = self.clock.now()
        for mb in self.mailboxes:
            mb.put(posture, now)
        if changed:
            # Logged at the loop's next turn, after the robots woken by the put have sent:
            # rendering a log line cold costs ~0.1 ms, not to be spent on the command's path.
            asyncio.get_running_loop().call_soon(functools.partial(
                log.info, "posture", state=posture.state, label=posture.label, wearer=self.wearer,
                confidence=round(posture.confidence, 3), t=round(posture.t, 3)))
            if posture.state is not None:
                self.postures[posture.state] += 1
        return changed
