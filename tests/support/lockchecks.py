"""The lock's checks that every object store must pass (S3 in storage/test_s3.py, GCS in
storage/test_gcs.py): each takes the store's URL of a prefix and ``listing(url)``, every object under a
prefix by its name there."""

from __future__ import annotations

import json
import threading
import time
import warnings

import pytest


def race(prefix: str, n: int, ttl=None) -> list:
    """``n`` threads taking the lock of ``prefix`` at one moment: each one's lock, or None if refused."""
    from occgen.storage import ObjectLock, OutputLocked

    results, start = [], threading.Barrier(n)

    def take():
        start.wait()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the takeover's warning, once a thread
            try:
                results.append(ObjectLock(prefix, ttl=ttl).acquire())
            except OutputLocked:
                results.append(None)

    threads = [threading.Thread(target=take) for _ in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return results


def expires_and_is_taken_over(url: str, listing) -> None:
    """A lock whose owner stops renewing expires; the next run takes it over, saying whose it was,
    with a compare-and-swap (no "no compare-and-swap" warning); the old owner cannot free it."""
    from occgen.core.errors import OccgenWarning
    from occgen.storage import ObjectLock, OutputLocked

    first = ObjectLock(url, ttl=0.6).acquire()
    with pytest.raises(OutputLocked, match="in use by another occgen run"):
        ObjectLock(url).acquire()
    first._stop.set()  # its owner stops renewing, as a killed run does
    time.sleep(0.8)
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        second = ObjectLock(url).acquire()
    said = [str(w.message) for w in seen if issubclass(w.category, OccgenWarning)]
    assert any("let its lock expire" in m for m in said), said
    assert not any("no compare-and-swap" in m for m in said), said
    with pytest.raises(OutputLocked, match="taken over"):
        first.refresh()
    first.release()  # not its lock any more: left alone
    assert ".occgen.lock" in listing(url)
    second.release()
    assert listing(url) == {}


def one_run_gets_it(url: str, rounds: int = 3, n: int = 4) -> None:
    """Of ``n`` runs taking a free lock at once, exactly one gets it."""
    for attempt in range(rounds):
        winners = [r for r in race(f"{url}-{attempt}", n) if r is not None]
        assert len(winners) == 1, winners
        winners[0].release()


def one_run_takes_over(url: str, plant, listing, rounds: int = 4, n: int = 6) -> None:
    """Of ``n`` runs taking over one expired lock at once, exactly one wins, by construction (the
    takeover is a compare-and-swap); ``plant(prefix_url, body)`` writes the expired lock."""
    for attempt in range(rounds):
        prefix = f"{url}-{attempt}"
        expired = {"state": "held", "token": "dead", "pid": 1, "host": "gone", "expires": time.time() - 5}
        plant(prefix, json.dumps(expired).encode())
        results = race(prefix, n, ttl=60)
        winners = [r for r in results if r is not None]
        assert len(winners) == 1 and len(results) == n, results
        assert json.loads(listing(prefix)[".occgen.lock"])["token"] == winners[0].token
        winners[0].refresh()  # the winner's renewal finds its own lock
        winners[0].release()
        assert listing(prefix) == {}
