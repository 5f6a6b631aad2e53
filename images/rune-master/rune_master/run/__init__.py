"""rune_master.run: one experiment's life, from bring-up to its results on disk.

:class:`~.lifecycle.ExperimentRun` puts a site (:mod:`rune_master.site`), the step
(:mod:`rune_master.step`) and the results (:mod:`rune_master.results`) in order, and owns the
states ``created → starting → running ⇄ paused → stopping → stopped | failed``.
"""
