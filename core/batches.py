"""Independent batches of work on a thread pool, delivered in order.

`ordered(n, work, pool=None, cancel=None, abort=None)` yields
(i, work(i, stop)) for i = 0 .. n-1 in that order, whatever order the
workers finish in: callers that splat results in batch order get the same
image bit for bit for any thread count. At most one batch per worker is in
flight beyond the one being consumed, so memory stays a few batches
whatever the image size.

Only the calling thread calls `cancel` (front ends' callables may not be
thread-safe: Blender's `test_break`) and `abort`; workers receive `stop`, a
callable that turns true when the caller gives up, and should check it
between their own steps. `cancel()` true raises Cancelled; `abort()` true
(a time budget spent) stops before the next batch, after which the
generator's `.aborted` is True. Either way the workers still running are
told to stop and waited for before control returns, so nothing is left
writing into the caller's data.
"""

from __future__ import annotations

import collections
import concurrent.futures
import threading

from .errors import Cancelled

POLL = 0.05   # seconds between cancel checks while waiting for a worker


class ordered:
    def __init__(self, n, work, pool=None, cancel=None, abort=None):
        self.n, self.work, self.pool = int(n), work, pool
        self.cancel, self.abort = cancel, abort
        self.aborted = False

    def _check(self):
        if self.cancel is not None and self.cancel():
            raise Cancelled()
        if self.abort is not None and self.abort():
            self.aborted = True
        return self.aborted

    def __iter__(self):
        if self.pool is None or self.n <= 1:
            for i in range(self.n):
                if self._check():
                    return
                yield i, self.work(i, self.cancel)
            return
        stop = threading.Event()
        queue = collections.deque()
        nxt = 0

        def fill():   # every worker busy; False: stop (aborted)
            nonlocal nxt
            while nxt < self.n and len(queue) < self.pool._max_workers:
                if self._check():
                    return False
                queue.append((nxt, self.pool.submit(self.work, nxt, stop.is_set)))
                nxt += 1
            return True

        try:
            while nxt < self.n or queue:
                if not fill():
                    return
                i, fut = queue[0]
                while True:
                    try:
                        res = fut.result(timeout=POLL)
                        break
                    except concurrent.futures.TimeoutError:
                        if self._check():
                            return
                queue.popleft()
                # the workers go on while the caller consumes this result
                if not fill():
                    return
                yield i, res
        finally:
            if queue:   # cancelled, aborted or closed early: stop the workers, wait for them
                stop.set()
                concurrent.futures.wait([f for _, f in queue])
