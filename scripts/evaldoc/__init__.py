"""The docs' evaluation figures, made by the commands the docs show, and the docs' tables written
from them: a small package of its own.

* :mod:`.settings`: the data, the stored figures (``docs/eval-results.json``), the docs, the
  documented runs and their commands;
* :mod:`.runs`: the runner, which runs every documented command and stores the figures;
* :mod:`.blocks`: the docs' blocks, each written from the stored figures alone;
* :mod:`.drift`: the drift check, the default run again on a few pairs against the stored figures;
* :mod:`.scaling`: the training scaling curve (``python -m scripts.evaldoc.scaling``).

Run it from the repository's root: ``python -m scripts.evaldoc --help``; import its modules
(``from scripts.evaldoc import blocks``), which import nothing at the package's import.  Method names, the
paper's claim and its figures come from the library (:mod:`occgen.evaluation`).
"""
