"""rune_master.site.swarm: an experiment across the nodes of a Docker Swarm.

The swarm's services and overlays (:mod:`.services`), the master's side of the nodes' agents
(:mod:`.cluster`), the agent itself (:mod:`.agent`, ``rune agent``) and the wire between them
(:mod:`.wire`).
"""
