"""What every command shares: one-line errors, progress bars, the engine and output options."""

from __future__ import annotations

import functools
import shlex
import signal
import sys
import time
import warnings

import click
from tqdm import tqdm

from occgen.errors import ConfigError, OccgenError, OccgenWarning

from . import _interrupted_while_starting
from .options import error_line


def _command_line() -> str:
    return " ".join(["occgen"] + [shlex.quote(a) for a in sys.argv[1:]])


def _show_warning(message, category, filename, lineno, file=None, line=None):
    """occgen's warnings as one line each; anyone else's as Python shows them."""
    if issubclass(category, OccgenWarning):
        click.echo(f"warning: {message}", err=True)
    else:
        _python_showwarning(message, category, filename, lineno, file, line)


_python_showwarning = warnings.showwarning
warnings.showwarning = _show_warning


class Terminated(KeyboardInterrupt):
    """SIGTERM or SIGHUP (a scheduler's kill, a preemption, a closed terminal), raised where Ctrl-C
    would be, so that a run ends the same way: workers stopped, finished shards kept."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def _terminated(signum, frame):
    raise Terminated(signum)


def friendly_errors(fn):
    """Show the library's own errors (:class:`OccgenError`) as one line; a bug keeps its traceback.
    Ctrl-C, SIGTERM and SIGHUP end a run alike, with exit status 128 + the signal's number."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            if signal.getsignal(signal.SIGINT) is _interrupted_while_starting:  # Ctrl-C is KeyboardInterrupt again
                signal.signal(signal.SIGINT, signal.default_int_handler)
            for ending in (signal.SIGTERM, signal.SIGHUP):
                if signal.getsignal(ending) in (_interrupted_while_starting, signal.SIG_DFL):
                    signal.signal(ending, _terminated)
            return fn(*args, **kwargs)
        except KeyboardInterrupt as e:
            signum = e.signum if isinstance(e, Terminated) else signal.SIGINT
            what = "interrupted" if signum == signal.SIGINT else f"stopped by {signal.Signals(signum).name}"
            click.echo(f"\n{what}; run the same command again to resume", err=True)
            sys.exit(128 + signum)
        except ConfigError as e:
            raise click.ClickException(error_line(e)) from None
        except OccgenError as e:
            raise click.ClickException(str(e)) from None
        except ModuleNotFoundError as e:  # an optional extra that is not installed
            raise click.ClickException(f"{e}; install the occgen extra that provides it (see the README)") from None
        except OSError as e:  # the environment, not occgen: a file that cannot be read or written
            if e.filename:
                raise click.ClickException(f"{e.filename}: {e.strerror}") from None
            raise

    return wrapper


class Progress:
    """A tqdm bar fed by the library's ``progress(n)`` callbacks; opened once the total is known."""

    def __init__(self, unit: str, desc: str, total: int | None = None):
        self.unit, self.desc = unit, desc
        self.bar = None
        self._noted = False
        self.total = 0
        self.start = time.perf_counter()
        if total is not None:
            self.set_total(total)

    def set_total(self, total: int, note: str = "") -> None:
        """Open the bar; ``note`` shows beside it until the first update."""
        self.total = total
        self.bar = tqdm(total=total, unit=self.unit, desc=self.desc, dynamic_ncols=True, file=sys.stderr)
        if note:
            self.bar.set_postfix_str(note)
        self._noted = bool(note)
        self.start = time.perf_counter()

    def __call__(self, n: int) -> None:
        if self.bar is None:
            self.set_total(0)
        if self._noted:
            self.bar.set_postfix_str("", refresh=False)
            self._noted = False
        self.bar.update(n)

    update = __call__

    def set_postfix(self, **values) -> None:
        if self.bar is not None:
            self.bar.set_postfix(values, refresh=False)

    def close(self) -> float:
        if self.bar is not None:
            self.bar.close()
        return time.perf_counter() - self.start


def engine_options(fn):
    """--workers, --engine and --ray-address, shared by the shard stages."""
    fn = click.option("--ray-address", default=None, metavar="ADDR",
                      help="--engine ray: the cluster to join (default: RAY_ADDRESS, else start a local one).")(fn)
    fn = click.option("--engine", default="local", show_default=True, type=click.Choice(["local", "ray"]),
                      help="local: a process pool on this machine; ray: Ray tasks (pip install 'occgen[ray]'). "
                           "Both write the same bytes.")(fn)
    return click.option("--workers", default=1, show_default=True, type=click.IntRange(1),
                        help="Worker processes (local) or CPUs in flight (ray).")(fn)


def cache_option(fn):
    """--cache-dir: where the object pack is kept (a cache, shared by later runs)."""
    return click.option("--cache-dir", default=None, type=click.Path(file_okay=False), metavar="DIR",
                        help="Folder for caches made from the inputs (the object pack), shared by later runs "
                             "(default: $OCCGEN_CACHE_DIR, else $XDG_CACHE_HOME/occgen, else ~/.cache/occgen).")(fn)


def output_options(kind: str):
    """--out (always a folder) and --overwrite, for a command that writes ``kind``."""

    def decorate(fn):
        fn = click.option("--overwrite", is_flag=True,
                          help="Replace an output that a different run made (only occgen's own files in it).")(fn)
        return click.option("--out", required=True, type=click.Path(file_okay=False), metavar="DIR",
                            help=f"Output folder for {kind}.")(fn)

    return decorate


def run_with_bar(stage, cfg, out, unit: str, desc: str, *, workers: int, overwrite: bool, engine: str = "local",
                 ray_address: str | None = None) -> tuple[dict, float, int]:
    """Run a library stage with a progress bar; return (manifest, seconds, units)."""
    bar = Progress(unit, desc)
    try:
        manifest = stage(cfg, out, workers=workers, engine=engine, ray_address=ray_address, overwrite=overwrite,
                         command=_command_line(), progress=bar,
                         on_plan=lambda total: bar.set_total(total, "starting workers" if workers > 1 else ""))
    finally:
        seconds = bar.close()
    return manifest, seconds, bar.total


def summary(manifest: dict, seconds: float, unit_count: int, unit: str) -> None:
    rate = unit_count / seconds if seconds > 0 else float("inf")
    click.echo(f"wrote {manifest['rows']} rows in {len(manifest['shards'])} shards "
               f"({manifest['bytes'] / 1e6:.1f} MB) in {seconds:.1f}s, {rate:.1f} {unit}/s")


