"""Which backend this kernel can run: probed once when an experiment starts.

The probe runs on a short-lived thread that ``unshare``s a throwaway network namespace
(nothing else on the host sees it, and it vanishes with the thread), and asks the kernel to
add a netem qdisc on that namespace's loopback. Success → ``netem``; the kernel's "unknown
qdisc kind" → ``nfqueue`` (needs HTB and NFQUEUE, which the nfqueue backend checks when it
attaches). No forks, no ``tc``.
"""

from __future__ import annotations

import threading

from channel.netns import unshare_net
from channel.shaper.netlink import NetlinkError, Request, RtnlSocket, netem_qdisc

LOOPBACK_IFINDEX = 1


def kernel_has_netem() -> bool:
    """True if a netem qdisc can be created (in a throwaway netns); OSError if no probe."""
    outcome: list[bool | BaseException] = []

    def probe() -> None:
        try:
            unshare_net()
            rtnl = RtnlSocket.open()
            try:
                message = netem_qdisc(
                    LOOPBACK_IFINDEX, 0x10000, 0xFFFFFFFF,
                    delay_us=1000, jitter_us=0, loss_u32=0, limit=1000, create=True,
                )  # fmt: skip
                rtnl.transact([Request(message, "probe: add netem qdisc")])
                outcome.append(True)
            finally:
                rtnl.close()
        except NetlinkError as err:
            outcome.append(False if err.errno == 2 else err)
        except BaseException as err:
            outcome.append(err)

    thread = threading.Thread(target=probe, name="shaper-probe", daemon=True)
    thread.start()
    thread.join(timeout=10)
    if not outcome:
        raise OSError("netem probe did not finish")
    if isinstance(outcome[0], BaseException):
        raise OSError(f"netem probe failed: {outcome[0]}") from outcome[0]
    return outcome[0]


def probe_backend() -> str:
    """The name of the backend to use on this kernel: ``netem`` or ``nfqueue``."""
    return "netem" if kernel_has_netem() else "nfqueue"
