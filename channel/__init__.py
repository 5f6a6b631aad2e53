"""channel: the emulated WLAN.

Two halves, each pure where it can be:

* the ΔQ model (QOMET's, see ``../shared/QOMET_MODEL.md``): node positions and radio settings in,
  for every ordered pair loss, delay, jitter and bandwidth out (:mod:`channel.deltaq` holds the
  record both halves speak);
* the shapers (:mod:`channel.shaper`): a sender's row of ΔQ in, tc / netfilter state of that
  sender's experiment interface out.
"""
