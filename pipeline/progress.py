"""A rich progress bar (or nothing), for generations and Monte Carlo jobs."""

import sys


class Bar:
    """``advance()`` per item done, ``log(msg)`` above the bar, ``close()`` at the end."""

    def __init__(self, on, total, label, unit=""):
        self.p = None
        if on and total:
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                Progress,
                TimeElapsedColumn,
                TimeRemainingColumn,
            )

            self.p = Progress("[progress.description]{task.description}", BarColumn(),
                              MofNCompleteColumn(), unit, TimeElapsedColumn(),
                              TimeRemainingColumn(), transient=True)
            self.p.start()
            self.task = self.p.add_task(label, total=total)

    def advance(self):
        if self.p:
            self.p.advance(self.task)

    def log(self, msg):
        if self.p:
            self.p.console.print(msg)
        else:
            print(msg, file=sys.stderr)

    def close(self):
        if self.p:
            self.p.stop()
