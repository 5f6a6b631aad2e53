"""The thesis' two environments, and the connection range the model gives them.

The thesis (table 6.1/6.2) uses QOMET with indoor α = 5.6, σ = 2.0 and outdoor α = 3.32,
σ = 2.0, and reports ranges of ≈ 18.3 m and ≈ 100 m. QOMET has no range parameter: a link ends
where its loss becomes intolerable, and with QOMET's defaults (Pt 20 dBm, cisco_abg) the FER
cap at 1 Mb/s is reached at 23.05 m (α 5.6) and 198.9 m (α 3.32). The two ranges need link
budgets of 70.70 dB and 66.40 dB (``docs/qomet-model.md`` §8), so no single transmit power
gives both. The project keeps ONE definition of "connected" (:func:`channel.model.connected`:
loss rate at the lowest rate below 1 %) and gives each preset its own transmit power:

* ``indoor``: α 5.6, σ 2.0, Pt 15.0 dBm → 18.26 m (802.11b, cisco_abg, 1024 B packets);
* ``outdoor``: α 3.32, σ 2.0, Pt 10.8 dBm → 100.25 m (same radio otherwise).

:func:`connection_range` computes these with σ = 0 by bisection on the model itself, so the
range and the Map Manager's neighbour test cannot drift apart.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from channel.model import CONNECTED_MAX_LOSS, WlanModel, connected
from channel.radio import Compat, Environment, Preset, Radio

INDOOR = Preset(
    name="indoor",
    environment=Environment(alpha=5.6, sigma_db=2.0),
    radio=Radio(pt_dbm=15.0),
    note="Pt 15 dBm: connected (loss < 1 % at 1 Mb/s) up to 18.26 m with σ = 0",
)
OUTDOOR = Preset(
    name="outdoor",
    environment=Environment(alpha=3.32, sigma_db=2.0),
    radio=Radio(pt_dbm=10.8),
    note="Pt 10.8 dBm: connected (loss < 1 % at 1 Mb/s) up to 100.25 m with σ = 0",
)
PRESETS: dict[str, Preset] = {p.name: p for p in (INDOOR, OUTDOOR)}


def preset(name: str) -> Preset:
    """The preset called ``name``; the error lists the known ones."""
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown environment preset {name!r}; known: "
                         f"{', '.join(sorted(PRESETS))}") from None


def connection_range(
    chosen: Preset | str,
    compat: Compat = Compat.DEFAULT,
    max_loss: float = CONNECTED_MAX_LOSS,
    far_m: float = 1e5,
) -> float:
    """Largest distance (m) at which two of the preset's radios are :func:`connected`, σ = 0."""
    p = preset(chosen) if isinstance(chosen, str) else chosen
    quiet = dataclasses.replace(p.environment, sigma_db=0.0)
    model = WlanModel([p.radio, p.radio], quiet, p.packet_size, compat, interference=False)

    def linked(distance: float) -> bool:
        q = model.step(np.array([[0.0, 0.0], [distance, 0.0]]))
        return bool(connected(q, max_loss)[0, 1])

    near, far = 0.1, far_m
    if not linked(near):
        return 0.0
    if linked(far):
        return far
    for _ in range(80):
        mid = 0.5 * (near + far)
        near, far = (mid, far) if linked(mid) else (near, mid)
    return near
