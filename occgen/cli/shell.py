"""What every command shares: one-line errors, progress bars, the engine and output options."""

from __future__ import annotations

import functools
import logging
import shlex
import signal
import sys
import time
import warnings

import click
from tqdm import tqdm

from occgen import api
from occgen.core.config import WORKERS_MAX
from occgen.core.errors import ConfigError, OccgenError, OccgenWarning
from occgen.runtime import signals
from occgen.runtime.engine import ENGINES

from .options import LocalPath, Location, error_line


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

#: what asyncio says of an object store client's background work left behind when a connection
#: breaks (s3fs and gcsfs run on aiohttp): the failure itself reaches the user as occgen's one line
ASYNC_LEFTOVERS = ("Task exception was never retrieved", "Future exception was never retrieved",
                   "Unclosed client session", "Unclosed connector")


def _not_async_leftover(record: logging.LogRecord) -> bool:
    return not str(record.msg).startswith(ASYNC_LEFTOVERS)


logging.getLogger("asyncio").addFilter(_not_async_leftover)


def friendly_errors(fn):
    """Show the library's own errors (:class:`OccgenError`) as one line; a bug keeps its traceback.
    Ctrl-C, SIGTERM and SIGHUP end a run alike, with exit status 128 + the signal's number."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            signals.endings_as_ctrl_c()
            return fn(*args, **kwargs)
        except KeyboardInterrupt as e:
            signals.ending()
            signum = signals.first_ending() or signals.signal_of(e)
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


#: how progress is shown: bar (a tqdm bar), log (a line per interval, for a log file), none, or
#: auto (a bar on a terminal, else log lines); set by ``occgen --progress`` or OCCGEN_PROGRESS
PROGRESS_MODES = ("auto", "bar", "log", "none")
progress_mode = "auto"
#: a log line is written when this share of the total more is done, or this many seconds have passed
LOG_SHARE, LOG_SECONDS = 0.05, 30.0


def _shown_mode() -> str:
    if progress_mode != "auto":
        return progress_mode
    return "bar" if sys.stderr.isatty() else "log"


class _LogLines:
    """Progress as plain lines on stderr, one every 5% or every 30 s (whichever comes first), then
    one at the end: what a scheduler, CI or ``nohup`` log should hold instead of a bar's thousands
    of carriage-return updates."""

    def __init__(self, total: int, unit: str, desc: str):
        self.total, self.unit, self.desc = total, unit, desc
        self.n, self.postfix = 0, ""
        self.start = self._last_time = time.perf_counter()
        self._last_n = 0

    def _line(self) -> None:
        elapsed = time.perf_counter() - self.start
        rate = self.n / elapsed if elapsed > 0 else 0.0
        share = f" ({100 * self.n / self.total:.0f}%)" if self.total else ""
        left = f", {(self.total - self.n) / rate:.0f} s left" if self.total and rate > 0 and self.n < self.total else ""
        extra = f", {self.postfix}" if self.postfix else ""
        sys.stderr.write(f"{self.desc}: {self.n:,}{f'/{self.total:,}' if self.total else ''} {self.unit}{share}, "
                         f"{rate:.1f} {self.unit}/s, {elapsed:.0f} s{left}{extra}\n")
        sys.stderr.flush()
        self._last_time, self._last_n = time.perf_counter(), self.n

    def update(self, n: int) -> None:
        self.n += n
        if (self.total and self.n - self._last_n >= LOG_SHARE * self.total) or \
                time.perf_counter() - self._last_time >= LOG_SECONDS:
            self._line()

    def set_postfix_str(self, text: str, refresh: bool = True) -> None:
        self.postfix = text

    def set_postfix(self, values: dict, refresh: bool = True) -> None:
        self.postfix = ", ".join(f"{k}={v}" for k, v in values.items())

    def close(self) -> None:
        if self.n != self._last_n or not self.n:
            self._line()


class _Silent:
    def update(self, n: int) -> None:
        pass

    def set_postfix_str(self, text: str, refresh: bool = True) -> None:
        pass

    def set_postfix(self, values: dict, refresh: bool = True) -> None:
        pass

    def close(self) -> None:
        pass


class Progress:
    """One piece of work's progress (a task of :mod:`occgen.core.progress`), shown as
    ``occgen --progress`` says (a tqdm bar, log lines, or nothing); ``note`` shows beside it until
    it first advances."""

    def __init__(self, total: int, unit: str, desc: str, note: str = ""):
        self.total = total
        mode = _shown_mode()
        if mode == "bar":
            self.bar = tqdm(total=total, unit=unit, desc=desc, dynamic_ncols=True, file=sys.stderr)
        elif mode == "log":
            self.bar = _LogLines(total, unit, desc)
        else:
            self.bar = _Silent()
        if note:
            self.bar.set_postfix_str(note)
        self._noted = bool(note)
        self._closed = False
        self.start = time.perf_counter()

    def advance(self, n: int) -> None:
        if self._noted:
            self.bar.set_postfix_str("", refresh=False)
            self._noted = False
        self.bar.update(n)

    def note(self, **values) -> None:
        self.bar.set_postfix(values, refresh=False)

    def close(self) -> None:
        """Close the bar, once however often this is called."""
        if not self._closed:
            self.bar.close()
            self._closed = True


class Bars:
    """The CLI's side of :mod:`occgen.core.progress`: each piece of work the library plans gets its own
    :class:`Progress`; ``note`` shows beside the first until it moves (``starting workers``)."""

    def __init__(self, note: str = ""):
        self._note = note
        self.tasks: list[Progress] = []
        self._made = time.perf_counter()

    def plan(self, total: int | None, unit: str, desc: str) -> Progress:
        task = Progress(total or 0, unit, desc, "" if self.tasks else self._note)
        self.tasks.append(task)
        return task

    @property
    def total(self) -> int:
        """The units of the first piece planned (a stage's photos, samples or rows)."""
        return self.tasks[0].total if self.tasks else 0

    def close(self) -> float:
        """Close every bar; the seconds since the first piece was planned."""
        for task in self.tasks:
            task.close()
        return time.perf_counter() - (self.tasks[0].start if self.tasks else self._made)


def engine_options(fn):
    """--workers, --engine and --ray-address, shared by the shard stages."""
    fn = click.option("--ray-address", default=None, metavar="ADDR",
                      help="--engine ray: the cluster to join (default: RAY_ADDRESS, else start a local one).")(fn)
    fn = click.option("--engine", default="local", show_default=True, type=click.Choice(ENGINES.names()),
                      help="local: a process pool on this machine; ray: Ray tasks (pip install 'occgen[ray]'). "
                           "Both write the same bytes.")(fn)
    return click.option("--workers", default=1, show_default=True, type=click.IntRange(1, WORKERS_MAX),
                        help="Worker processes (local) or CPUs in flight (ray).")(fn)


def cache_option(fn):
    """--cache-dir: where the object pack (and eval's aligned faces) are kept, shared by later runs."""
    return click.option("--cache-dir", default=None, type=click.Path(file_okay=False), metavar="DIR",
                        help="Folder for caches made from the inputs (the object pack; eval's aligned faces), "
                             "shared by later runs "
                             "(default: $OCCGEN_CACHE_DIR, else $XDG_CACHE_HOME/occgen, else ~/.cache/occgen).")(fn)


def output_options(kind: str, remote: bool = True):
    """--out (always a folder; with ``remote``, a local one or a URL) and --overwrite, for a command
    that writes ``kind``."""

    def decorate(fn):
        fn = click.option("--overwrite", is_flag=True,
                          help="Replace an output that a different run made (only occgen's own files in it).")(fn)
        if not remote:
            return click.option("--out", required=True, type=LocalPath(file_okay=False), metavar="DIR",
                                help=f"Output folder for {kind}.")(fn)
        return click.option("--out", required=True, type=Location(file_okay=False), metavar="DIR|URL",
                            help=f"Output folder for {kind}: a local folder, or a URL in object storage "
                                 "(s3://bucket/prefix, gs://..., with the store's own credentials).")(fn)

    return decorate


def run_with_bar(cfg, out, *, workers: int, overwrite: bool, engine: str = "local",
                 ray_address: str | None = None, **options) -> tuple[dict, float, int]:
    """Run a shard stage through ``occgen.run`` with a progress bar; return (manifest, seconds, units)."""
    bars = Bars("starting workers" if workers > 1 else "")
    try:
        manifest = api.run(cfg, out, workers=workers, engine=engine, ray_address=ray_address, overwrite=overwrite,
                           command=_command_line(), progress=bars, **options)
    finally:
        seconds = bars.close()
    return manifest, seconds, bars.total


def summary(manifest: dict, seconds: float, unit_count: int, unit: str) -> None:
    rate = unit_count / seconds if seconds > 0 else float("inf")
    click.echo(f"wrote {manifest['rows']} rows in {len(manifest['shards'])} shards "
               f"({manifest['bytes'] / 1e6:.1f} MB) in {seconds:.1f}s, {rate:.1f} {unit}/s")


