"""structlog set-up: JSON lines under systemd (or when asked), readable lines on a terminal."""

from __future__ import annotations

import logging
import os
import sys

import structlog

_LEVELS = {"debug": logging.DEBUG, "info": logging.INFO, "warning": logging.WARNING, "error": logging.ERROR}


def setup_logging(fmt: str = "auto", level: str = "info") -> None:
    if fmt == "auto":
        # systemd sets INVOCATION_ID / JOURNAL_STREAM for the services it starts.
        under_systemd = "INVOCATION_ID" in os.environ or "JOURNAL_STREAM" in os.environ
        fmt = "json" if under_systemd else "console"
    renderer: structlog.typing.Processor
    if fmt == "json":
        renderer = structlog.processors.JSONRenderer()
    else:
        renderer = structlog.dev.ConsoleRenderer(colors=sys.stderr.isatty())
    structlog.configure(
        processors=[
            structlog.contextvars.merge_contextvars,
            structlog.processors.add_log_level,
            structlog.processors.TimeStamper(fmt="iso", utc=True),
            renderer,
        ],
        wrapper_class=structlog.make_filtering_bound_logger(_LEVELS[level]),
        logger_factory=structlog.PrintLoggerFactory(file=sys.stderr),
        cache_logger_on_first_use=False,
    )
