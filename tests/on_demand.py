"""A module fixture's expensive results (trainings), each made when a test first asks for it."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any


class OnDemand(dict):
    """``runs[key]`` is ``make(key)``, computed once, on the first access: a module fixture
    that returns one shares its results without making those no selected test needs."""

    def __init__(self, make: Callable[[Any], Any]):
        super().__init__()
        self.make = make

    def __missing__(self, key):
        self[key] = value = self.make(key)
        return value
