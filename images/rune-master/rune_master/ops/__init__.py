"""rune_master.ops: the machine, whatever ran on it: ``rune down`` (:mod:`.cleanup`) removes
everything the testbed labelled, ``rune verify`` (:mod:`.verify`) lists what is left."""
