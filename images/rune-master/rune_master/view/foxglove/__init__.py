"""A run in the tools roboticists use (docs/foxglove.md): Foxglove's well-known messages built
from the view's frames and records (:mod:`.messages`, pure), written as one MCAP file from a
results folder (:mod:`.export`, ``rune export DIR --mcap``), or served live over Foxglove's
WebSocket protocol while a run steps (:mod:`.live`, ``rune run --foxglove``).

``mcap`` and ``foxglove-sdk`` are the ``foxglove`` extra (in the rune-master image, not in the
spaces'): :mod:`.messages` needs neither, :mod:`.export` needs ``mcap``, :mod:`.live`
``foxglove-sdk``.
"""
