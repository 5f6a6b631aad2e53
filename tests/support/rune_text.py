"""RUNE definition files for tests and benchmarks, written from what differs between them.

Test support, not part of the product. Every experiment has the Map Manager and a CONDUIT each
way between it and every robot (a robot that cannot reach it never passes a step); what a test
chooses is where each SPACE runs and which robots may talk.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

EVERY_ROBOT = (("rb*", "rb*"),)


def rune_definition(robots: Mapping[str, str], conduits: Sequence[tuple[str, str]] = EVERY_ROBOT,
                    map_manager: str = "local") -> str:
    """``robots``: SPACE name or pattern → host (``{"rb[01-03]": "local"}``); ``conduits``:
    (from, to) among the robots, beyond the Map Manager's."""
    spaces = [f"SPACE(map_manager, {map_manager}, map_manager.so.1)",
              *(f"SPACE({name}, {host}, robot.so.1)" for name, host in robots.items())]
    links = [("rb*", "map_manager"), ("map_manager", "rb*"), *conduits]
    return "\n".join(["BGNSPACELIST", *spaces, "ENDSPACELIST", "BGNCONDUITLIST",
                      *(f"CONDUIT({a}, {b})" for a, b in links), "ENDCONDUITLIST", ""])


def side_by_side(robots: int, name: str = "t", *, preset: str = "indoor",
                 time_limit_s: float = 10.0, mode: str | None = None, spacing_m: float = 5.0,
                 length_m: float = 10.0, sigma: float | None = None) -> str:
    """A scenario of ``robots`` robots ``spacing_m`` apart, each driving ``length_m`` along x
    (rb01 first, priorities 1, 2, …): what a test needs when what it tests is not the motion."""
    env = f"preset: {preset}" + (f", sigma: {sigma:g}" if sigma is not None else "")
    lines = [f"name: {name}", f"environment: {{{env}}}", f"time_limit_s: {time_limit_s:g}"]
    lines += [f"mode: {mode}"] if mode else []
    lines += ["robots:"] + [
        f"  - {{id: rb{i:02d}, priority: {i}, source: [0, {spacing_m * (i - 1):g}], "
        f"destination: [{length_m:g}, {spacing_m * (i - 1):g}]}}" for i in range(1, robots + 1)]
    return "\n".join([*lines, ""])
