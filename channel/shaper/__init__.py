"""Shapers: write each robot's row of ΔQ into its experiment interface's egress.

Start at ``base.py`` (the interface and the kernel plumbing), then ``spec.py`` (the pure ΔQ →
spec step and its quantisation), ``rules.py`` (nft/iptables text, broadcast policy),
``netem.py`` and ``nfqueue.py`` (the two sender-side kernel backends), ``medium.py`` (per
receiver and per hop, on the bridge: broadcast, multicast, relays), ``scheduler.py`` (the user-space
delay line for kernels without sch_netem), ``batch.py``/``step.py`` (the vectorised per-step
path), ``netlink.py`` (sockets per netns, messages packed by hand) and ``neighbours.py``
(room in the host-wide ARP table for n·(n−1) pairs). The namespaces it works in are
:class:`channel.netns.Netns` objects; the tests' namespace lab, packet probes and a recording
shaper live under ``tests/support``.

Typical use by the master::

    name = choose_backend(settings.shaper)         # "auto" probes the kernel
    shaper = BACKENDS.create(name)
    shaper.attach("robot3", LocalNetns.of_pid(pid), "eth1", {"robot4": "10.1.0.5", ...})
    shaper.apply_matrix(matrix)                     # every step: a DeltaQMatrix, all senders
    shaper.apply("robot3", row)                     # or one sender from DeltaQ records
    shaper.close()                                  # removes everything it made

``shaper.name`` is the backend's name for run metadata and status. Both apply calls return
the number of pairs whose quantised ΔQ changed (only those are reprogrammed).
"""

from __future__ import annotations

from collections.abc import Callable

from channel.shaper.base import Shaper, ShaperError
from channel.shaper.medium import MediumShaper
from channel.shaper.netem import NetemShaper
from channel.shaper.nfqueue import NfqueueShaper
from channel.shaper.probe import probe_backend
from channel.shaper.spec import QuantisedDeltaQ, quantise, shaping_spec

AUTO = "auto"
MEDIUM = "medium"


class BackendRegistry:
    """Shaper backends by name; an unknown name is an error that lists the known ones."""

    def __init__(self) -> None:
        self._factories: dict[str, Callable[[], Shaper]] = {}

    def register(self, name: str, factory: Callable[[], Shaper]) -> None:
        if name in self._factories or name == AUTO:
            raise ValueError(f"shaper backend {name!r} is already registered or reserved")
        self._factories[name] = factory

    def names(self) -> list[str]:
        return sorted(self._factories)

    def create(self, name: str) -> Shaper:
        try:
            factory = self._factories[name]
        except KeyError:
            raise ValueError(
                f"unknown shaper backend {name!r}; known: {', '.join(self.names())}, or {AUTO!r}"
            ) from None
        return factory()


BACKENDS = BackendRegistry()
BACKENDS.register("netem", NetemShaper)
BACKENDS.register("nfqueue", NfqueueShaper)
#: per receiver and per hop, on the bridge (broadcast, multicast, relays); chosen, never auto
BACKENDS.register(MEDIUM, MediumShaper)


def choose_backend(
    setting: str | None = AUTO,
    probe: Callable[[], str] = probe_backend,
    registry: BackendRegistry = BACKENDS,
) -> str:
    """The backend name to use: the setting if it names one, else what the kernel supports."""
    if setting in (None, "", AUTO):
        return probe()
    registry.names()  # a typo fails here, before any container starts
    if setting not in registry.names():
        registry.create(setting)  # raises the error that lists the valid names
    return setting


__all__ = [
    "AUTO",
    "BACKENDS",
    "MEDIUM",
    "BackendRegistry",
    "MediumShaper",
    "NetemShaper",
    "NfqueueShaper",
    "QuantisedDeltaQ",
    "Shaper",
    "ShaperError",
    "choose_backend",
    "probe_backend",
    "quantise",
    "shaping_spec",
]
