"""The browser view: ``mbc-gcs fly --web`` and ``mbc-gcs replay --web`` (:mod:`.server`), over
the plain data of :mod:`.scene`. The page and its script are in ``static/``; plotly.js comes
from the plotly Python package."""

from .scene import parse_web_address
from .server import SnapshotHub, WebError, WebView

__all__ = ("SnapshotHub", "WebError", "WebView", "parse_web_address")
