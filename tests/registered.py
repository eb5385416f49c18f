"""Taking a test's toy entry out of a registry again (the package only ever adds entries)."""

from __future__ import annotations

from cps_bench.config.registry import Registry


def unregister(registry: Registry, name: str) -> None:
    """Remove ``name`` from ``registry`` and bump its version, so dependants rebuild."""
    del registry._entries[name]
    registry.version += 1
