"""The live view's frames: what the page draws, computed from a running experiment or from a
results folder. Nothing here speaks HTTP (that is :mod:`rune_master.control.view_routes`).

One encoder, two sources (docs/design.md, "The live view"):

* :mod:`.frames` — one step of the world as the page draws it (:class:`~.frames.Snapshot`:
  positions to the centimetre, each robot's state, the WLAN links with their loss in 5 %
  levels, the moving obstacles) and the frames sent for it: a full one first, then per step
  only what changed (:func:`~.frames.delta_frame`);
* :mod:`.live` — the source of a running experiment: the step engine hands it each step's
  world and ΔQ (:meth:`~.live.LiveView.observe`); the page's streams read it;
* :mod:`.replay` — the source of a finished run, from its results folder alone (``rune view``),
  read through :mod:`.folder` (nothing outside the folder, no links, regular files only) and
  validated by :mod:`.records` (one pydantic model for each thing it reads);

The page itself (``rune_master/control/static/``: one HTML, one JS and one CSS file, drawn on
a ``<canvas>``, nothing fetched from anywhere but the master), its routes and its sign-in are
the control API's (:mod:`rune_master.control.view_routes`, :mod:`rune_master.control.auth`).
"""
