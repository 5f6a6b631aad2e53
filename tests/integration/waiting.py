"""Polling for the integration tier: wait on real state, never on a fixed sleep.

The one implementation is ``tests/support/polling.py`` (the unit tier's too, with its asyncio
side); this name stays for the integration tests that import it.
"""

from __future__ import annotations

from polling import wait_for

__all__ = ["wait_for"]
