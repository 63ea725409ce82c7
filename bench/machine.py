"""What the benchmarks report about the machine beside their timings.

These machines are virtual and shared: the host may run another guest on our cores
("steal" time).  A timing taken while seconds were stolen is slower than the code is, so
every benchmark reports the steal seconds over its own run.
"""

from pathlib import Path

import numpy as np

_STAT = Path("/proc/stat")


def steal_s():
    """CPU seconds stolen from this guest since boot (all cores), or None off Linux."""
    try:
        fields = _STAT.read_text().split("\n", 1)[0].split()
    except OSError:
        return None
    return int(fields[8]) / 100.0 if len(fields) > 8 else None


class Steal:
    """``with Steal() as s: ...`` then ``s.seconds`` (None where unknown)."""

    def __enter__(self):
        self._t0 = steal_s()
        self.seconds = None
        return self

    def __exit__(self, *exc):
        t1 = steal_s()
        if self._t0 is not None and t1 is not None:
            self.seconds = round(t1 - self._t0, 2)
        return False


def _probe_kernel():
    from numba import njit

    @njit(cache=True)
    def probe(n, P):  # small-matrix products in L1, like a filter step; no memory traffic
        m = P.shape[0]
        Q = np.empty_like(P)
        for _ in range(n):
            for i in range(m):
                for j in range(m):
                    a = 0.0
                    for k in range(m):
                        a += P[i, k] * P[j, k]
                    Q[i, j] = a * 1e-3 + P[i, j] * 0.999
            P[:] = Q
        return P[0, 0]
    return probe


def _probe_cpu_s(steps, barrier, out):
    """Put the CPU seconds of ``steps`` probe iterations in this process on ``out``, timed
    after every process of the barrier has compiled (or loaded) the kernel."""
    import time

    probe = _probe_kernel()
    P = np.eye(21) * 0.5
    probe(1, P)
    barrier.wait()
    t0 = time.process_time()
    probe(steps, P)
    out.put(time.process_time() - t0)


def _probe(steps, n):
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    barrier, out = ctx.Barrier(n), ctx.Queue()
    procs = [ctx.Process(target=_probe_cpu_s, args=(steps, barrier, out)) for _ in range(n)]
    for p in procs:
        p.start()
    cpu = [out.get() for _ in procs]
    for p in procs:
        p.join()
    return sum(cpu) / n


def host_pair_ratio(steps=60000):
    """How much slower the same fixed compute runs in two processes at once than in one
    (1.0: the two cores are independent).  A control taken beside a speedup: the code's
    parallel efficiency cannot beat what the host gives at that moment."""
    alone = _probe(steps, 1)
    pair = _probe(steps, 2)
    alone = (alone + _probe(steps, 1)) / 2
    return round(pair / alone, 3)
