"""The commands that make a folder: one module each (``extract``, ``compose``, ``render``,
``embed``, ``export``, ``preview``).  Each declares itself to :mod:`occgen.runtime.stage`; none
imports another."""
