"""The core every room stands on: configs that validate themselves (:mod:`.config`), the errors
(:mod:`.errors`), registries of named things (:mod:`.registry`), the progress protocol
(:mod:`.progress`), bounded waits and stop requests (:mod:`.stopping`) and the kill points of the
kill-and-resume tests (:mod:`.faults`).  It imports nothing else of occgen."""
