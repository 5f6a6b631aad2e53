"""rune_master.site: where an experiment's spaces run, and everything done to them there.

A :class:`~.base.Site` brings the spaces up, shapes their WLAN every step, kills, pauses and
thaws them for faults, stops them one at a time, collects their logs and tears everything
down. Two sites implement it: one Docker engine (:mod:`.engine_site`) and a Docker Swarm
(:mod:`.swarm`), whose agents run the one engine's node work on every node (:mod:`.node`).
The run (:mod:`rune_master.run`) talks to a site only through the interface.
"""
