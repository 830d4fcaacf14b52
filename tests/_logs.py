"""A logging handler that keeps the messages it hears, for tests that read logs across a module
fixture (``caplog`` lives for one test only)."""

from __future__ import annotations

import logging


class LogMessages(logging.Handler):
    """Every message logged at INFO or above while it is attached, in ``said``."""

    def __init__(self):
        super().__init__(logging.INFO)
        self.said: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.said.append(record.getMessage())
