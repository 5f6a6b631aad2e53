"""The run's figures as PNG, drawn like the thesis' chapters 6 and 7.

* ``trajectories.png`` — every robot's path with obstacles to scale (Figures 6.2–6.7; discs,
  rotated boxes and polygons as they are): equal aspect, sources ``o``, destinations ``*``,
  first obstacle sightings ``^``, robot ids at their sources (up to :data:`LABEL_MAX` robots),
  moving obstacles' routes dashed;
* ``time_to_goal.png`` — time from source to destination against the ideal straight line at
  top speed, per robot (Figure 7.1; with several runs, one bar group per run and the ideal);
* ``waiting_turns.png`` — waiting time and number of turns per robot (Figures 7.2 and 7.3);
* ``link_<src>_<dst>.png`` — the watched pair's ΔQ against emulated time: loss, delay and
  jitter, bandwidth; spans without a link are shaded;
* ``progress.png`` (a run with faults only) — every robot's distance to its destination, and
  the robots arrived and the spaces live, against emulated time.

The faults of the run (the summary's ``faults`` section) are drawn on every figure against
emulated time: each interval a fault was in force is a light translucent span in its kind's
colour (:data:`FAULT_COLOURS`; one never healed reaches the end of the plot), a kill — an
instant — a vertical line, with one legend entry per kind present. On the trajectories a killed
robot's last logged position is an ``X`` with its id.

Everything is drawn from the summary and the results folder's files, with the Agg backend (no
display is needed, in CI or in a container).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.patches import Circle, Patch
from matplotlib.patches import Polygon as MplPolygon

from rune_master.results.files import RunFiles
from rune_master.results.summary import flow_series
from runespace import shapes
from runespace.shapes import shape_from_json

LABEL_MAX = 20  # more robots than this: ids are not written on the map
DPI = 110

#: The colour of a kind of fault on the time plots (a span of it is drawn at FAULT_ALPHA).
FAULT_COLOURS = {"kill": "tab:red", "pause": "tab:orange", "partition": "tab:purple",
                 "isolate": "tab:brown", "link": "tab:olive"}
FAULT_ALPHA = 0.18


def _colours(n: int) -> list:
    cmap = plt.get_cmap("tab10" if n <= 10 else "tab20" if n <= 20 else "turbo")
    return [cmap(i if n <= 20 else i / max(n - 1, 1)) for i in range(n)]


def save_figure(fig, path: Path) -> Path:
    fig.savefig(path, dpi=DPI, bbox_inches="tight")  # legends below an axis stay in
    plt.close(fig)
    return path


def _intervals(summary: dict) -> list[dict]:
    return (summary.get("faults") or {}).get("intervals") or []


def shade_faults(ax, intervals: Sequence[dict], end_t: float, step_s: float,
                 legend: bool = True, annotate: bool = False) -> None:
    """Every fault interval on a time axis: a span from ``from_t`` to ``to_t`` (never healed:
    ``end_t``; at least a step wide), a kill a vertical line. Artists carry the gid
    ``fault:<id>``; ``legend``: one entry per kind; ``annotate``: kills name their targets."""
    seen: set[str] = set()
    for i in intervals:
        kind, colour = i["kind"], FAULT_COLOURS.get(i["kind"], "tab:gray")
        label = f"fault: {kind}" if legend and kind not in seen else None
        seen.add(kind)
        if kind == "kill":
            ax.axvline(i["from_t"], color=colour, lw=1.2, alpha=0.8, label=label, zorder=1,
                       gid=f"fault:{i['fault']}")
            if annotate:
                ax.annotate(f"kill {', '.join(i['targets'])}", (i["from_t"], 0.98),
                            xycoords=ax.get_xaxis_transform(), rotation=90, fontsize=7,
                            ha="right", va="top", color=colour)
            continue
        to = i["to_t"] if i["to_t"] is not None else max(end_t, i["from_t"])
        ax.axvspan(i["from_t"], max(to, i["from_t"] + step_s), color=colour, alpha=FAULT_ALPHA,
                   lw=0, label=label, zorder=0, gid=f"fault:{i['fault']}")


def _obstacle_patch(o: dict) -> Patch:
    """The obstacle to scale: a disc, a rotated box or a polygon (convex or concave)."""
    style = {"facecolor": "0.6", "edgecolor": "0.2", "lw": 0.8, "zorder": 2}
    body = shape_from_json(o["position"], o["shape"])
    if isinstance(body, shapes.Circle):
        return Circle(body.centre, body.radius, **style)
    return MplPolygon(body.corners(), closed=True, **style)


def _draw_obstacles(ax, obstacles: list[dict]) -> None:
    for o in obstacles:
        x, y = o["position"]
        ax.add_patch(_obstacle_patch(o))
        motion = o.get("motion")
        if motion:
            route = np.array([o["position"], *motion["waypoints"]]
                             + ([o["position"]] if motion.get("loop") else []))
            ax.plot(route[:, 0], route[:, 1], ls="--", color="0.4", lw=0.8, zorder=1)
        if len(obstacles) <= LABEL_MAX:
            ax.annotate(o["id"], (x, y), fontsize=7, ha="center", va="center", zorder=3)


def trajectories(files: RunFiles, summary: dict, path: Path) -> Path:
    robots = files.scenario.get("robots", [])
    size = 7.0 if len(robots) <= 20 else 9.0
    fig, ax = plt.subplots(figsize=(size, size))
    _draw_obstacles(ax, files.scenario.get("obstacles", []))
    sightings = {d["robot"]: d for d in summary.get("detections", [])}
    killed = {t: i["from_step"] for i in _intervals(summary) if i["kind"] == "kill"
              for t in i["targets"]}
    for r, colour in zip(robots, _colours(len(robots)), strict=True):
        steps = [e for e in files.robots.get(r["id"], []) if e.get("event") == "step"]
        pts = np.array([e["position"] for e in steps] or [r["source"]], dtype=float)
        lw = 1.4 if len(robots) <= 20 else 0.8
        ax.plot(pts[:, 0], pts[:, 1], color=colour, lw=lw, zorder=4)
        ax.plot(*r["source"], "o", color=colour, ms=5, zorder=5)
        ax.plot(*r["destination"], "*", color=colour, ms=9, mec="k", mew=0.4, zorder=5)
        if r["id"] in sightings:
            ax.plot(*sightings[r["id"]]["position"], "^", color=colour, mec="k", mew=0.5,
                    ms=7, zorder=6)
        if len(robots) <= LABEL_MAX:
            ax.annotate(r["id"], r["source"], textcoords="offset points", xytext=(4, 4),
                        fontsize=8, color=colour, zorder=6)
        if r["id"] in killed and steps:  # where it stopped: its last position before the kill
            last = [e for e in steps if e["step"] <= killed[r["id"]]] or steps
            ax.plot(*last[-1]["position"], "X", color=colour, mec="k", mew=0.6, ms=10,
                    zorder=7, gid=f"killed:{r['id']}")
            ax.annotate(r["id"], last[-1]["position"], textcoords="offset points",
                        xytext=(6, -10), fontsize=8, fontweight="bold", color=colour, zorder=7)
    ax.margins(0.06)
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, lw=0.3)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"{summary['scenario']}: robot trajectories (algorithm {summary['algorithm']}, "
                 f"{summary['arrived']}/{summary['robot_count']} arrived, "
                 f"{summary['collisions']} collisions)", fontsize=10)
    ax.plot([], [], "o", color="0.3", label="source")
    ax.plot([], [], "*", color="0.3", label="destination")
    if sightings:
        ax.plot([], [], "^", color="0.3", label="first obstacle sighting")
    if any(r["id"] in killed for r in robots):
        ax.plot([], [], "X", color="0.3", mec="k", mew=0.6, label="killed (fault)")
    ax.legend(loc="best", fontsize=7)
    fig.tight_layout()
    return save_figure(fig, path)


def bar_figure(n: int, rows: int = 1):
    width = min(max(6.0, 0.35 * n + 2.0), 24.0)
    return plt.subplots(rows, 1, figsize=(width, 3.2 * rows + 0.6), squeeze=False)


def robot_ticks(ax, ids: list[str]) -> None:
    ax.set_xticks(np.arange(len(ids)))
    ax.set_xticklabels(ids, rotation=90 if len(ids) > 12 else 0, fontsize=7 if len(ids) > 30 else 8)
    ax.set_xlim(-0.6, len(ids) - 0.4)
    ax.grid(True, axis="y", lw=0.3)


def time_to_goal(summaries: Sequence[dict], labels: Sequence[str], path: Path) -> Path:
    """Figure 7.1: one bar per run and one for the ideal, per robot (no bar: not arrived)."""
    ids = [r["id"] for r in summaries[0]["robots"]]
    fig, axes = bar_figure(len(ids))
    ax = axes[0, 0]
    groups = len(summaries) + 1
    w = 0.8 / groups
    x = np.arange(len(ids))
    for g, (s, label) in enumerate(zip(summaries, labels, strict=True)):
        by_id = {r["id"]: r for r in s["robots"]}
        v = [by_id.get(i, {}).get("time_to_goal_s") for i in ids]
        ax.bar(x + (g - (groups - 1) / 2) * w, [np.nan if t is None else t for t in v], w,
               label=label)
    ideal = [r["ideal_s"] for r in summaries[0]["robots"]]
    ax.bar(x + (groups - 1) / 2 * w, ideal, w, label="ideal (straight, top speed)", color="0.7")
    robot_ticks(ax, ids)
    ax.set_ylabel("time from source to destination (s)")
    ax.set_title(f"{summaries[0]['scenario']}: time to goal per robot", fontsize=10)
    ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.12 if len(ids) <= 12
                                                               else -0.22), ncol=groups)
    fig.tight_layout()
    return save_figure(fig, path)


def waiting_turns(summary: dict, path: Path) -> Path:
    """Figures 7.2/7.3: waiting time (top) and number of turns (bottom) per robot."""
    ids = [r["id"] for r in summary["robots"]]
    fig, axes = bar_figure(len(ids), rows=2)
    x = np.arange(len(ids))
    axes[0, 0].bar(x, [r["waiting_s"] for r in summary["robots"]], 0.6, color="tab:orange")
    axes[0, 0].set_ylabel("waiting time (s)")
    axes[1, 0].bar(x, [r["turns"] for r in summary["robots"]], 0.6, color="tab:blue")
    axes[1, 0].set_ylabel("turns")
    axes[1, 0].yaxis.get_major_locator().set_params(integer=True)
    for ax in axes[:, 0]:
        robot_ticks(ax, ids)
        ax.set_ylim(bottom=0, top=max(ax.get_ylim()[1], 1.0))
    axes[0, 0].set_title(f"{summary['scenario']}: waiting time and turns per robot "
                         f"(algorithm {summary['algorithm']})", fontsize=10)
    fig.tight_layout()
    return save_figure(fig, path)


def link_series(master: list[dict]) -> tuple[tuple[str, str] | None, dict[str, np.ndarray]]:
    """The watched pair and its ΔQ per step (t, loss, delay_ms, jitter_ms, bandwidth, linked)."""
    watch = next((e for e in master if e.get("event") == "link_watch"), None)
    steps = [e for e in master if e.get("event") == "step" and "link" in e]
    keys = ("loss", "delay_ms", "jitter_ms", "bandwidth_bps", "linked")
    series = {"t": np.array([e["t"] for e in steps], dtype=float)}
    series.update({k: np.array([e["link"][k] for e in steps], dtype=float) for k in keys})
    return ((watch["src"], watch["dst"]) if watch else None), series


def link_quality(master: list[dict], path_for: Callable[[tuple[str, str]], Path],
                 arrivals: dict[str, float] | None = None, faults: Sequence[dict] = (),
                 step_s: float = 0.25) -> Path | None:
    """Loss, delay/jitter and bandwidth of the watched pair (None if the run watched none);
    the pair's arrivals are marked (an arrived robot that leaves the field has no link), and
    the fault intervals (the summary's ``faults.intervals``) shaded."""
    pair, s = link_series(master)
    if pair is None or len(s["t"]) == 0:
        return None
    fig, axes = plt.subplots(3, 1, figsize=(8, 6.5), sharex=True)
    t, down = s["t"], s["linked"] < 0.5

    def up(values: np.ndarray) -> np.ndarray:  # a cut pair has no delay or bandwidth to draw
        return np.where(down, np.nan, values)

    axes[0].plot(t, 100 * s["loss"], color="tab:red", lw=1)
    axes[0].set_ylabel("loss (%)")
    axes[1].plot(t, up(s["delay_ms"]), color="tab:blue", lw=1, label="delay")
    axes[1].plot(t, up(s["jitter_ms"]), color="tab:cyan", lw=1, label="jitter")
    axes[1].set_ylabel("ms")
    axes[1].legend(fontsize=8)
    axes[2].plot(t, up(s["bandwidth_bps"]) / 1e6, color="tab:green", lw=1)
    axes[2].set_ylabel("bandwidth (Mbit/s)")
    axes[2].set_xlabel("emulated time (s)")
    for ax in axes:
        ax.grid(True, lw=0.3)
        if down.any():
            ax.fill_between(t, 0, 1, where=down, transform=ax.get_xaxis_transform(),
                            color="0.85", step="mid", label="no link" if ax is axes[0] else None)
    for ax in axes:
        shade_faults(ax, faults, float(t.max()), step_s, legend=ax is axes[0],
                     annotate=ax is axes[0])
    for robot in pair:
        if (arrivals or {}).get(robot) is not None:
            for ax in axes:
                ax.axvline(arrivals[robot], color="0.3", ls=":", lw=1)
            axes[0].annotate(f"{robot} arrived", (arrivals[robot], 50), rotation=90,
                             fontsize=7, ha="right", va="center")
    if faults:  # the kinds and "no link" beside the plot, off the curves
        axes[0].legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    elif down.any():
        axes[0].legend(fontsize=8)
    axes[0].set_title(f"ΔQ from {pair[0]} to {pair[1]} over emulated time", fontsize=10)
    fig.tight_layout()
    return save_figure(fig, path_for(pair))


def progress(files: RunFiles, summary: dict, path: Path) -> Path | None:
    """Every robot's distance to its destination (top) and the robots arrived and the spaces
    live (bottom) against emulated time, the fault intervals shaded (None: no step logged)."""
    robots = files.scenario.get("robots", [])
    steps = [e for e in files.master if e.get("event") == "step"]
    if not steps:
        return None
    fig, axes = plt.subplots(2, 1, figsize=(8, 6), sharex=True,
                             gridspec_kw={"height_ratios": [2, 1]})
    killed = {t: i["from_step"] for i in _intervals(summary) if i["kind"] == "kill"
              for t in i["targets"]}
    end_t = float(steps[-1]["t"])
    for r, colour in zip(robots, _colours(len(robots)), strict=True):
        log = [e for e in files.robots.get(r["id"], []) if e.get("event") == "step"]
        if not log:
            continue
        settings = next((e for e in files.robots[r["id"]] if e.get("event") == "settings"), r)
        dst = np.asarray(settings["destination"], dtype=float)
        t = np.array([e["t"] for e in log], dtype=float)
        d = np.linalg.norm(np.array([e["position"] for e in log], dtype=float) - dst, axis=1)
        end_t = max(end_t, float(t[-1]))
        axes[0].plot(t, d, color=colour, lw=1.2 if len(robots) <= 20 else 0.6,
                     label=r["id"] if len(robots) <= LABEL_MAX else None)
        if r["id"] in killed:
            k = max(int(np.searchsorted([e["step"] for e in log], killed[r["id"]], "right")) - 1,
                    0)
            axes[0].plot(t[k], d[k], "X", color=colour, mec="k", mew=0.6, ms=8, zorder=5)
    axes[0].set_ylabel("distance to destination (m)")
    axes[0].set_ylim(bottom=0)
    t = np.array([e["t"] for e in steps], dtype=float)
    axes[1].step(t, [e.get("arrived", 0) for e in steps], where="post", color="tab:green",
                 label="robots arrived")
    axes[1].step(t, [e.get("live", 0) for e in steps], where="post", color="0.3",
                 label="spaces live")
    axes[1].set_ylabel("count")
    axes[1].set_ylim(bottom=0)
    axes[1].yaxis.get_major_locator().set_params(integer=True)
    axes[1].set_xlabel("emulated time (s)")
    intervals = _intervals(summary)
    for ax in axes:
        ax.grid(True, lw=0.3)
        shade_faults(ax, intervals, end_t, summary.get("step_s", 0.25), legend=ax is axes[1],
                     annotate=ax is axes[0])
    if len(robots) <= LABEL_MAX:
        axes[0].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0),
                       ncol=1 if len(robots) <= 12 else 2)
    axes[1].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    axes[0].set_title(f"{summary['scenario']}: progress and faults over emulated time",
                      fontsize=10)
    fig.tight_layout()
    return save_figure(fig, path)


#: Emulated seconds over which a flow's delivery is counted, for its plot.
DELIVERY_WINDOW_S = 5.0


def flows(files: RunFiles, summary: dict, path: Path) -> Path | None:
    """Each watched flow over emulated time: the hops its probes took (top), the share of
    probes delivered in each window (middle), their one-way delay (bottom). None: no flows."""
    series = flow_series(files.scenario, files.robots)
    if not series:
        return None
    step_s = summary.get("step_s", 0.25)
    fig, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    for (name, s), colour in zip(series.items(), _colours(len(series)), strict=True):
        got = s["received"]
        t = np.array(list(got), dtype=float) * step_s
        axes[0].step(t, [h if h is not None else np.nan for _, h in got.values()],
                     where="post", color=colour, label=name)
        axes[2].plot(t, [d for d, _ in got.values()], ".", ms=2, color=colour)
        if s["sent"]:
            sent = np.array(s["sent"], dtype=float) * step_s
            edges = np.arange(0.0, sent[-1] + DELIVERY_WINDOW_S, DELIVERY_WINDOW_S)
            n_sent, _ = np.histogram(sent, edges)
            n_got, _ = np.histogram(t, edges)
            share = np.where(n_sent > 0, n_got / np.maximum(n_sent, 1), np.nan)
            axes[1].step(edges[:-1], share, where="post", color=colour)
    axes[0].set_ylabel("hops")
    axes[0].yaxis.get_major_locator().set_params(integer=True)
    axes[1].set_ylabel(f"delivered ({DELIVERY_WINDOW_S:g} s)")
    axes[1].set_ylim(0, 1.05)
    axes[2].set_ylabel("one-way delay (ms)")
    axes[2].set_xlabel("emulated time (s)")
    for ax in axes:
        ax.grid(True, lw=0.3)
    axes[0].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    axes[0].set_title(f"{summary['scenario']}: watched flows over emulated time", fontsize=10)
    fig.tight_layout()
    return save_figure(fig, path)


def iperf3(summary: dict, path: Path) -> Path | None:
    """An iperf3 server's seconds beside the model's (results.programs): the rate that
    arrived and the rate the watched pair's ΔQ lets through (top), the datagrams lost and the
    model's loss (bottom), over the test's wall time. None: no iperf3 server was modelled."""
    servers = {s: v for s, v in ((summary.get("programs") or {}).get("iperf3") or {}).items()
               if v["intervals"]}
    if not servers:
        return None
    fig, (rate, loss) = plt.subplots(2, 1, figsize=(8, 5.5), sharex=True)
    for (space, v), colour in zip(servers.items(), _colours(len(servers)), strict=True):
        ivs = v["intervals"]
        t = np.array([iv["end"] - ivs[0]["start"] for iv in ivs])
        rate.plot(t, [iv["rate_bps"] / 1e6 for iv in ivs], "o-", ms=3, color=colour,
                  label=f"{space}: iperf3 received")
        rate.plot(t, [iv["model_rate_bps"] / 1e6 for iv in ivs], "--", color="k",
                  label="model: min(offered, bandwidth)·(1 − loss)")
        rate.fill_between(t, [iv["model_rate_lo"] / 1e6 for iv in ivs],
                          [iv["model_rate_hi"] / 1e6 for iv in ivs], color="k", alpha=0.12,
                          lw=0, label="model, the second moved ±¼ s")
        rate.plot(t, [iv["model_bandwidth_bps"] / 1e6 for iv in ivs], ":", color="grey",
                  label="model: bandwidth")
        lost = [iv["lost"] / iv["total"] if iv["total"] else np.nan for iv in ivs]
        loss.plot(t, lost, "o", ms=3, color=colour, label=f"{space}: iperf3 lost/total")
        loss.plot(t, [iv["model_loss"] for iv in ivs], "--", color="k", label="model: loss")
        pair = " → ".join(v["pair"])
    rate.set_ylabel("Mbit/s")
    loss.set_ylabel("loss")
    loss.set_ylim(-0.02, 1.05)
    loss.set_xlabel("seconds into the test")
    for ax in (rate, loss):
        ax.grid(True, lw=0.3)
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    rate.set_title(f"{summary['scenario']}: iperf3 UDP over {pair} against its ΔQ", fontsize=10)
    fig.tight_layout()
    return save_figure(fig, path)


def state_delivery(summary: dict, path: Path) -> Path | None:
    """The MQTT example's state messages delivered to the base, by the publisher's distance
    from it when sent (results.programs). None: no MQTT base in the run."""
    mqtt = (summary.get("programs") or {}).get("delivery")
    if not mqtt or not mqtt["publishers"]:
        return None
    fig, (share, count) = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
    pubs = mqtt["publishers"]
    for (space, v), colour in zip(pubs.items(), _colours(len(pubs)), strict=True):
        bins = v["by_distance"]
        mid = [(b["from_m"] + b["to_m"]) / 2 for b in bins]
        share.plot(mid, [b["delivered"] / b["sent"] for b in bins], "o-", ms=3, color=colour,
                   label=f"{space}: {v['delivered']}/{v['sent']}")
        count.bar(mid, [b["sent"] for b in bins], width=1.6, color=colour, alpha=0.35)
    share.set_ylabel("delivered")
    share.set_ylim(-0.02, 1.05)
    count.set_ylabel("messages sent")
    count.set_xlabel(f"distance from {mqtt['base']} when sent (m)")
    for ax in (share, count):
        ax.grid(True, lw=0.3)
    share.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    share.set_title(f"{summary['scenario']}: state messages to {mqtt['base']} by distance",
                    fontsize=10)
    fig.tight_layout()
    return save_figure(fig, path)


def capture_fidelity(summary: dict, path: Path) -> Path | None:
    """The model against the packets, per captured pair that exchanged packets: the loss the
    packets measured against the model's (its 99 % interval as a bar), and the median one-way
    delay against the model's mean. None: nothing was captured."""
    pairs = (summary.get("capture") or {}).get("pairs") or []
    if not pairs:
        return None
    names = [f"{p['sender']}→{p['receiver']}" for p in pairs]
    fig, axes = bar_figure(len(pairs), rows=2)
    loss, delay = axes[:, 0]
    x = np.arange(len(pairs))
    model = [p.get("model") or {} for p in pairs]
    lo = [m.get("loss_99", [np.nan, np.nan])[0] for m in model]
    hi = [m.get("loss_99", [np.nan, np.nan])[1] for m in model]
    loss.bar(x, np.array(hi) - np.array(lo), bottom=lo, width=0.6, color="0.85",
             label="model: 99 % interval")
    loss.plot(x, [m.get("loss", np.nan) for m in model], "_", ms=14, color="k", label="model")
    loss.plot(x, [p["loss"] for p in pairs], "o", color="C3", label="packets")
    loss.set_ylabel("loss")
    loss.set_ylim(0, 1.05)
    loss.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    delay.plot(x, [m.get("delay_ms") or np.nan for m in model], "_", ms=14, color="k",
               label="model (mean)")
    delay.plot(x, [(p.get("delay_ms") or {}).get("median", np.nan) for p in pairs], "o",
               color="C0", label="packets (median)")
    delay.set_ylabel("one-way delay (ms)")
    delay.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    for ax in (loss, delay):
        robot_ticks(ax, names)
    loss.set_title(f"{summary['scenario']}: captured pairs, the packets against the model",
                   fontsize=10)
    fig.tight_layout()
    return save_figure(fig, path)


def draw_all(files: RunFiles, summary: dict) -> list[Path]:
    out = files.folder
    paths = [trajectories(files, summary, out / "trajectories.png"),
             time_to_goal([summary], [f"algorithm {summary['algorithm']}"],
                          out / "time_to_goal.png"),
             waiting_turns(summary, out / "waiting_turns.png")]
    arrivals = {r["id"]: r["time_to_goal_s"] for r in summary["robots"]}
    link = link_quality(files.master, lambda p: out / f"link_{p[0]}_{p[1]}.png", arrivals,
                        _intervals(summary), summary.get("step_s", 0.25))
    faulty = (summary.get("faults") or {}).get("injected")
    more = progress(files, summary, out / "progress.png") if faulty else None
    watched = flows(files, summary, out / "flows.png")
    captured = capture_fidelity(summary, out / "capture.png")
    programs = [iperf3(summary, out / "iperf3.png"), state_delivery(summary, out / "delivery.png")]
    return paths + [p for p in (link, more, watched, captured, *programs) if p]
