"""The ``occgen`` command line (installed as ``occgen.cli``)."""

from occgen.runtime import signals as _signals

# Ctrl-C, SIGTERM or SIGHUP before a command starts (while the CLI's modules load, while click
# parses) ends quietly too; each command makes them a clean stop as it starts (``friendly_errors``).
_signals.quiet_while_starting()
