"""One error base, one mapping to exit codes (docs/exit-codes.md)."""

from __future__ import annotations

import io

from uwbposed import exits, plugins
from uwbposed.commands.session import LinkError
from uwbposed.components.control import ControlError, SocketRefused, UntrustedSocket
from uwbposed.config import ConfigError, OptionsError, RefusedRun
from uwbposed.model import ModelError, ModelNotFound, ModelTimeout
from uwbposed.outputs import OutputError
from uwbposed.robots.base import RobotError
from uwbposed.sources.serial import SourceLost
from uwbposed.training.enrollment import EnrollError
from uwbposed.training.train import TrainError
from uwbposed.uwblog import UwblogError


def test_every_refusal_is_a_uwbposed_error_with_its_code() -> None:
    want = {
        ConfigError: exits.EX_CONFIG, RefusedRun: exits.EX_CONFIG, ModelError: exits.EX_CONFIG,
        plugins.PluginError: exits.EX_CONFIG, OptionsError: exits.EX_USAGE, ModelNotFound: exits.EX_NOINPUT,
        UwblogError: exits.EX_DATAERR, EnrollError: exits.EX_DATAERR, TrainError: exits.EX_DATAERR,
        SourceLost: exits.EX_UNAVAILABLE, ControlError: exits.EX_UNAVAILABLE, RobotError: exits.EX_UNAVAILABLE,
        LinkError: exits.EX_UNAVAILABLE, UntrustedSocket: exits.EX_NOPERM, SocketRefused: exits.EX_NOPERM,
        OutputError: exits.EX_CANTCREAT, ModelTimeout: exits.EX_CONFIG,
    }
    for cls, code in want.items():
        e = cls(["x"]) if issubclass(cls, ConfigError) else cls("x")
        assert isinstance(e, exits.UwbposedError) and exits.exit_code(e) == code, cls
    assert exits.exit_code(RuntimeError("a bug")) == exits.EX_SOFTWARE
    # What other code catches them as stays true.
    assert isinstance(SourceLost("x"), ConnectionError) and isinstance(UwblogError("x"), ValueError)


def test_report_prints_one_line_a_mistake() -> None:
    out = io.StringIO()
    assert exits.report(ConfigError(["a: one", "b: two"]), out) == exits.EX_CONFIG
    assert out.getvalue() == "config error: a: one\nconfig error: b: two\n"
    out = io.StringIO()
    assert exits.report(ModelNotFound("m.onnx: model file not found"), out) == exits.EX_NOINPUT
    assert out.getvalue() == "error: model: m.onnx: model file not found\n"
