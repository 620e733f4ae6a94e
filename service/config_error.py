"""The configuration's one exception, in a module of its own: ``ahrs-replay`` catches it
without importing :mod:`service.config` (its dataclasses and msgspec are a fifth of the
command's start-up) unless a ``--config`` is given. :mod:`service.config` re-exports it."""

from __future__ import annotations

__all__ = ["ConfigError"]


class ConfigError(ValueError):
    """A configuration problem; ``str()`` names the key and, when known, the file line."""

    def __init__(self, message: str, key: str | None = None, line: int | None = None, source: str | None = None):
        self.message = message
        self.key = key
        self.line = line
        self.source = source
        where = ""
        if source is not None and line is not None:
            where = f"{source}:{line}: "
        elif source is not None:
            where = f"{source}: "
        elif line is not None:
            where = f"line {line}: "
        keypart = f"key '{key}': " if key else ""
        super().__init__(f"{where}{keypart}{message}")
