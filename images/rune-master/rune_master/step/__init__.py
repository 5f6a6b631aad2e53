"""rune_master.step: one step of an experiment, the lock-step of RUNE.

The barrier (:mod:`.barrier`) and the endpoint the spaces reach it on (:mod:`.space_endpoint`),
the step clock (:mod:`.clock`), the ΔQ of every robot pair (:mod:`.deltaq`), the faults laid
at a step (:mod:`.faults`) and the step loop that puts them in order (:mod:`.engine`). Nothing
here knows where the spaces run: the engine is handed a ``shape`` call and a fault a
``control`` call, by the run (:mod:`rune_master.run`).
"""
