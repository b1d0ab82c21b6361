"""Errors shared by modules that would otherwise import each other: ``SceneError`` (raised by scene.py's
validation and by the protocols' own checks in registry.py; ``scene.SceneError`` re-exports it)."""
from __future__ import annotations

from typing import Any


class SceneError(ValueError):
    """A scene value that cannot be run. ``field`` is ``section.key``."""

    def __init__(self, field_name: str, value: Any, allowed: str):
        self.field = field_name
        self.value = value
        self.allowed = allowed
        super().__init__(f"{field_name} = {value!r} is not allowed: {allowed}")
