"""What a run leaves for people: result files written atomically (:mod:`.files`), intervals
(:mod:`.stats`), progress on stderr (:mod:`.progress`) and figures (:mod:`.figures`, drawn by
a helper process: :mod:`.drawing`). Imports neither the engine nor the experiments."""
