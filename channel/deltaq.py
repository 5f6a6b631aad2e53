"""ΔQ: the network quality degradation of one ordered pair, as QOMET defines it.

This is the one record the model produces and the shapers consume; nothing else defines it.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class DeltaQ:
    """Quality degradation from one sender to one receiver during one step.

    ``loss`` is a probability in [0, 1] (netem wants percent: the shaper multiplies by 100);
    a pair with ``loss >= 1`` has no link and passes nothing.
    """

    loss: float
    delay_ms: float
    jitter_ms: float
    bandwidth_bps: float

    @property
    def cut(self) -> bool:
        """True when the pair has no link at all (out of range, or cut by the user)."""
        return self.loss >= 1.0 or self.bandwidth_bps <= 0.0


#: A pair the shaper must block completely.
NO_LINK = DeltaQ(loss=1.0, delay_ms=0.0, jitter_ms=0.0, bandwidth_bps=0.0)
