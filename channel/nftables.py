"""nft in-process: libnftables through ctypes, in whichever namespace the calling thread is in.

Bring-up loads two nft tables per robot (its CONDUIT table and the shaper's) and asks once
whether iptables made a table; as ``nsenter … nft`` each is a fork and exec of a program that
loads its libraries and reads the ruleset again, about 13 ms on these machines, where the same
command through the library costs well under one. A context's netlink socket is bound to the
namespace of the thread that made it, so a context is made for each command after entering the
namespace (:func:`channel.netns.entered_netns`) and freed before leaving it. ctypes
lets go of the GIL during the call: other threads go on, each in its own namespace.

The library is the one nft itself uses (Debian's ``libnftables1``, a dependency of the
``nftables`` package every image and host already has); where it is missing, :func:`load`
returns None and the caller forks nft as before.
"""

from __future__ import annotations

import ctypes
import ctypes.util
from dataclasses import dataclass
from functools import cache

NFT_CTX_DEFAULT = 0


@dataclass(frozen=True, slots=True)
class NftResult:
    returncode: int
    stdout: str
    stderr: str


class Nftables:
    """The few calls of libnftables' API (``libnftables(3)``) a command needs."""

    def __init__(self, lib: ctypes.CDLL) -> None:
        self._lib = lib
        lib.nft_ctx_new.restype = ctypes.c_void_p
        lib.nft_ctx_new.argtypes = [ctypes.c_uint32]
        lib.nft_ctx_free.argtypes = [ctypes.c_void_p]
        for name in ("nft_ctx_buffer_output", "nft_ctx_buffer_error"):
            getattr(lib, name).argtypes = [ctypes.c_void_p]
        for name in ("nft_ctx_get_output_buffer", "nft_ctx_get_error_buffer"):
            getattr(lib, name).argtypes = [ctypes.c_void_p]
            getattr(lib, name).restype = ctypes.c_char_p
        lib.nft_run_cmd_from_buffer.argtypes = [ctypes.c_void_p, ctypes.c_char_p]
        lib.nft_run_cmd_from_buffer.restype = ctypes.c_int

    def run(self, commands: str) -> NftResult:
        """Run ``commands`` (what ``nft -f -`` reads, or one command's words) in the calling
        thread's network namespace."""
        lib = self._lib
        ctx = lib.nft_ctx_new(NFT_CTX_DEFAULT)
        if not ctx:
            raise OSError("libnftables: nft_ctx_new failed")
        try:
            lib.nft_ctx_buffer_output(ctx)
            lib.nft_ctx_buffer_error(ctx)
            code = lib.nft_run_cmd_from_buffer(ctx, commands.encode())
            out = (lib.nft_ctx_get_output_buffer(ctx) or b"").decode(errors="replace")
            err = (lib.nft_ctx_get_error_buffer(ctx) or b"").decode(errors="replace")
        finally:
            lib.nft_ctx_free(ctx)
        return NftResult(0 if code == 0 else 1, out, err)


@cache
def load() -> Nftables | None:
    """The library, or None where the host has none."""
    name = ctypes.util.find_library("nftables") or "libnftables.so.1"
    try:
        return Nftables(ctypes.CDLL(name))
    except (OSError, AttributeError):
        return None


def commands_of(argv: list[str] | tuple[str, ...], input: str | None) -> str | None:
    """What an ``nft`` command line asks, as library input: ``nft -f -`` its standard input,
    ``nft list table ip filter`` its words; None for any other option (run the program)."""
    if list(argv[1:]) == ["-f", "-"]:
        return input or ""
    words = list(argv[1:])
    if input is None and words and not any(w.startswith("-") for w in words):
        return " ".join(words) + "\n"
    return None
