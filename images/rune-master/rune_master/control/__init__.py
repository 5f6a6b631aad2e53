"""rune_master.control: the master's HTTP face for the researcher.

:class:`~.testbed.Testbed` is the one facade the control API (:mod:`.api`) and the live
view's routes (:mod:`.view_routes`) call into; the request bodies (:mod:`.api_models`), what a
request may read and how large it may be (:mod:`.inputs`, :mod:`.api_limits`), the token
(:mod:`.auth`) and ``rune serve`` / ``rune view`` (:mod:`.server`).
"""
