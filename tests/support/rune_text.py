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


def side_by_side(robots: int, name: str = "t", preset: str = "indoor",
                 time_limit_s: float = 10.0) -> str:
    """A scenario of ``robots`` robots 5 m apart, each driving 10 m along x: the smallest that
    a test needs when what it tests is not the motion."""
    lines = [f"name: {name}", f"environment: {{preset: {preset}}}", "robots:"]
    lines += [f"  - {{id: rb{i:02d}, priority: {i}, source: [0, {5 * (i - 1)}], "
              f"destination: [10, {5 * (i - 1)}]}}" for i in range(1, robots + 1)]
    return "\n".join([*lines, f"time_limit_s: {time_limit_s:g}", ""])
