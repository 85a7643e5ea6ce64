"""The operator's live view: a small web page served by the daemon itself (``ui:`` in the config)."""

from uwbposed.components.ui.server import UiServer, ui_component

__all__ = ["UiServer", "ui_component"]
