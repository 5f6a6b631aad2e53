"""channel: the emulated WLAN.

Two halves, each pure where it can be:

* the ΔQ model (QOMET's, specified in ``docs/qomet-model.md``): node positions and radio
  settings in, for every ordered pair (or, ``WlanModel.step_in_reach``, every pair in reach:
  :mod:`channel.reach`) loss, delay, jitter and bandwidth out
  (:mod:`channel.deltaq` holds the record both halves speak). :class:`WlanModel` steps it,
  :func:`connected` is the one definition of "a link exists" (neighbour detection and the
  shaper both use it), and :mod:`channel.presets` holds the thesis' indoor/outdoor environments
  with their ranges; :mod:`channel.scenario` reads QOMET's XML scenarios and writes its
  ``.out`` format;
* the shapers (:mod:`channel.shaper`): a sender's row of ΔQ in, tc / netfilter state of that
  sender's experiment interface out.
"""

from channel.deltaq import NO_LINK, DeltaQ
from channel.model import CONNECTED_MAX_LOSS, PairQuality, ReachQuality, WlanModel, connected
from channel.presets import INDOOR, OUTDOOR, PRESETS, connection_range, preset
from channel.radio import Compat, Environment, Preset, Radio, Standard

__all__ = [
    "CONNECTED_MAX_LOSS",
    "INDOOR",
    "NO_LINK",
    "OUTDOOR",
    "PRESETS",
    "Compat",
    "DeltaQ",
    "Environment",
    "PairQuality",
    "Preset",
    "Radio",
    "ReachQuality",
    "Standard",
    "WlanModel",
    "connected",
    "connection_range",
    "preset",
]
