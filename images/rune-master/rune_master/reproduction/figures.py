"""Chapter 7's figures over many seeds, drawn like the one-run figures of :mod:`..results.plots`.

Per scenario and planner setting:

* ``fig7_1-<scenario>-<setting>.png`` — time from source to destination per robot, Algorithm 1
  and Algorithm 2 (mean over the complete runs, 95 % interval as an error bar, each seed a dot)
  beside the ideal straight line at top speed (Figure 7.1);
* ``fig7_2-…`` and ``fig7_3-…`` — waiting time (top) and turns (bottom) per robot for Algorithm
  1 and Algorithm 2 in the same form (Figures 7.2 and 7.3);

and per scenario ``totals-<scenario>.png``: the run totals of waiting time and turns, every seed
a dot, the two algorithms of one seed joined by a line (the pairing the tests use), one panel
per setting.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from rune_master.reproduction.statistics import Cell, CellStats, complete, estimate, per_robot
from rune_master.results.plots import bar_figure, plt, robot_ticks, save_figure

ALGORITHM_COLOURS = {1: "tab:blue", 2: "tab:orange"}
_DOT = {"s": 5, "alpha": 0.35, "linewidths": 0, "zorder": 3}


def _bars(ax, x: np.ndarray, offset: float, width: float, values: Mapping[str, list[float]],
          ids: Sequence[str], colour: str, label: str) -> None:
    """Mean bars with 95 % error bars and one dot per seed, per robot."""
    est = [estimate(values.get(i, [])) for i in ids]
    means = np.array([e.mean for e in est])
    err = np.array([[e.mean - e.lo, e.hi - e.mean] for e in est]).T
    ax.bar(x + offset, means, width, color=colour, alpha=0.75, label=label)
    ax.errorbar(x + offset, means, yerr=np.nan_to_num(err), fmt="none", ecolor="black",
                elinewidth=0.8, capsize=2)
    rng = np.random.default_rng(0)  # the same jitter every time: figures diff cleanly
    for k, i in enumerate(ids):
        v = values.get(i, [])
        ax.scatter(x[k] + offset + rng.uniform(-width / 4, width / 4, len(v)), v, color="black",
                   **_DOT)


def time_to_goal(records: Sequence[Mapping], scenario: str, setting: str, path: Path) -> Path:
    """Figure 7.1 over seeds."""
    runs = {a: [r for r in records if r["scenario"] == scenario and r["setting"] == setting
                and r["algorithm"] == a] for a in (1, 2)}
    times = {a: per_robot(rs, "time_to_goal_s") for a, rs in runs.items()}
    ideal = {rb["id"]: rb["ideal_s"] for rs in runs.values() for r in rs for rb in r["robots"]}
    ids = list(ideal)
    fig, axes = bar_figure(len(ids))
    ax, x, w = axes[0, 0], np.arange(len(ids)), 0.27
    for a, offset in ((1, -w), (2, 0.0)):
        done = sum(complete(r) for r in runs[a])
        _bars(ax, x, offset, w, times[a], ids, ALGORITHM_COLOURS[a],
              f"algorithm {a} ({done} of {len(runs[a])} runs complete)")
    ax.bar(x + w, [ideal[i] for i in ids], w, color="0.7", label="ideal (straight, top speed)")
    robot_ticks(ax, ids)
    ax.set_ylabel("time from source to destination (s)")
    ax.set_title(f"{scenario}, planner {setting}: time to goal per robot (mean, 95 % CI, seeds)",
                 fontsize=10)
    ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.12 if len(ids) <= 12
                                                               else -0.22), ncol=3)
    fig.tight_layout()
    return save_figure(fig, path)


def waiting_turns(records: Sequence[Mapping], scenario: str, setting: str, algorithm: int,
                  path: Path) -> Path:
    """Figure 7.2 (algorithm 1) or 7.3 (algorithm 2) over seeds."""
    runs = [r for r in records if r["scenario"] == scenario and r["setting"] == setting
            and r["algorithm"] == algorithm]
    ids = list(dict.fromkeys(rb["id"] for r in runs for rb in r["robots"]))
    fig, axes = bar_figure(len(ids), rows=2)
    x = np.arange(len(ids))
    colour = ALGORITHM_COLOURS[algorithm]
    _bars(axes[0, 0], x, 0.0, 0.6, per_robot(runs, "waiting_s"), ids, colour, "waiting")
    _bars(axes[1, 0], x, 0.0, 0.6, per_robot(runs, "turns"), ids, colour, "turns")
    axes[0, 0].set_ylabel("waiting time (s)")
    axes[1, 0].set_ylabel("turns")
    for ax in axes[:, 0]:
        robot_ticks(ax, ids)
        ax.set_ylim(bottom=0, top=max(ax.get_ylim()[1], 1.0))
    done = sum(complete(r) for r in runs)
    axes[0, 0].set_title(f"{scenario}, planner {setting}, algorithm {algorithm}: waiting time and "
                         f"turns per robot ({done} of {len(runs)} runs complete)", fontsize=10)
    fig.tight_layout()
    return save_figure(fig, path)


def totals(cells: Mapping[Cell, CellStats], scenario: str, settings: Sequence[str],
           path: Path) -> Path:
    """Run totals of waiting time and turns, the two algorithms of a seed joined."""
    fig, axes = plt.subplots(2, len(settings), figsize=(3.4 * len(settings) + 0.8, 6.0),
                             squeeze=False)
    for col, setting in enumerate(settings):
        pair = [cells.get(Cell(scenario, setting, a)) for a in (1, 2)]
        for row, (measure, label) in enumerate((("wait_s", "total waiting time (s)"),
                                                ("turns", "total turns"))):
            ax = axes[row, col]
            v1, v2 = ({} if c is None else c.values(measure) for c in pair)
            for seed in sorted(set(v1) & set(v2)):
                ax.plot([1, 2], [v1[seed], v2[seed]], color="0.6", lw=0.6, zorder=1)
            for a, values in ((1, v1), (2, v2)):
                ax.scatter(np.full(len(values), a), list(values.values()),
                           color=ALGORITHM_COLOURS[a], s=14, zorder=2)
                e = estimate(values.values())
                if e.n >= 2:
                    ax.errorbar([a + 0.18], [e.mean], yerr=[[e.mean - e.lo], [e.hi - e.mean]],
                                fmt="D", color="black", ms=4, capsize=3)
            ax.set_xticks([1, 2])
            ax.set_xticklabels(["algorithm 1", "algorithm 2"])
            ax.set_xlim(0.5, 2.6)
            ax.set_ylim(bottom=0)
            ax.grid(True, axis="y", lw=0.3)
            if col == 0:
                ax.set_ylabel(label)
            if row == 0:
                ax.set_title(f"planner {setting}", fontsize=10)
    fig.suptitle(f"{scenario}: run totals per seed (a line joins one seed's two runs; "
                 "diamond: mean, 95 % CI)", fontsize=10)
    fig.tight_layout()
    return save_figure(fig, path)


def draw_all(records: Sequence[Mapping], cells: Mapping[Cell, CellStats], out: Path
             ) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    drawn = []
    for scenario in dict.fromkeys(c.scenario for c in cells):
        settings = list(dict.fromkeys(c.setting for c in cells if c.scenario == scenario))
        for setting in settings:
            if not any(r["scenario"] == scenario and r["setting"] == setting and r["robots"]
                       for r in records):
                continue
            drawn.append(time_to_goal(records, scenario, setting,
                                      out / f"fig7_1-{scenario}-{setting}.png"))
            for algorithm, figure in ((1, "fig7_2"), (2, "fig7_3")):
                if Cell(scenario, setting, algorithm) in cells:  # no runs: no figure
                    drawn.append(waiting_turns(records, scenario, setting, algorithm,
                                               out / f"{figure}-{scenario}-{setting}.png"))
        drawn.append(totals(cells, scenario, settings, out / f"totals-{scenario}.png"))
    return drawn
