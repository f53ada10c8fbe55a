"""Imported first in the fork server that local workers come from (``engine.PRELOAD``), and
nowhere else: Ctrl-C is for the main process alone, which stops the workers itself.  Ignoring
SIGINT here, before any other module loads, means neither the server nor a worker forked from it
ever prints a KeyboardInterrupt traceback of its own.

It also points Arrow at the system allocator before pyarrow loads in the server: Arrow's default
(mimalloc) keeps freed memory for reuse, about 35 MB a worker, for a few percent of speed
(docs/PERFORMANCE.md).  A value the user set is kept."""

import os

os.environ.setdefault("ARROW_DEFAULT_MEMORY_POOL", "system")

from .signals import for_fork_server

for_fork_server()
