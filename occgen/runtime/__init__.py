"""How a command runs: the stage declarations and their registry (:mod:`.stage`), the output
shell that opens, locks, resumes and records an output (:mod:`.output`), the engines that run a
stage's shards (:mod:`.engine`) and the signals that stop a run (:mod:`.signals`)."""
