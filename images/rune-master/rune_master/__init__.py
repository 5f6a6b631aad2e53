"""rune_master: the RUNE-like master.

It reads an experiment (a RUNE definition file of SPACEs and CONDUITs, plus a scenario file),
brings one container per space up on two Docker networks, steps every space through a barrier,
pushes ΔQ from :mod:`channel` into the shapers every step, and serves the REST control API.
"""
