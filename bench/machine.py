"""What the benchmarks report about the machine beside their timings.

These machines are virtual and shared: the host may run another guest on our cores
("steal" time).  A timing taken while seconds were stolen is slower than the code is, so
every benchmark reports the steal seconds over its own run.
"""

from pathlib import Path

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
