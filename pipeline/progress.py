"""A rich progress bar (or nothing), for generations and Monte Carlo runs.

One line: the label, the bar, items done of the total, the rate (items a second, over
rich's recent window), the time elapsed and the time left (ETA).  The same bar is driven
by the completions of either executor (local processes or a Dask cluster)."""

import sys


def _rate_column(unit):
    from rich.progress import ProgressColumn
    from rich.text import Text

    class RateColumn(ProgressColumn):
        """Items a second (``-`` until two have been counted)."""

        def render(self, task):
            speed = task.finished_speed or task.speed
            if speed is None:
                return Text(f"- {unit}/s", style="progress.data.speed")
            return Text(f"{speed:.3g} {unit}/s", style="progress.data.speed")

    return RateColumn()


class Bar:
    """``advance()`` per item done, ``log(msg)`` above the bar, ``close()`` at the end.

    ``console``, a ``rich.console.Console``, is where the bar is drawn (default: the
    terminal's stderr-aware console of rich)."""

    def __init__(self, on, total, label, unit="", console=None):
        self.p = None
        if on and total:
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                Progress,
                TextColumn,
                TimeElapsedColumn,
                TimeRemainingColumn,
            )

            self.p = Progress(TextColumn("[progress.description]{task.description}"),
                              BarColumn(), MofNCompleteColumn(), TextColumn(unit),
                              _rate_column(unit or "items"), TimeElapsedColumn(),
                              TextColumn("eta"), TimeRemainingColumn(), transient=True,
                              console=console)
            self.p.start()
            self.task = self.p.add_task(label, total=total)

    def advance(self):
        if self.p:
            self.p.advance(self.task)

    def text(self):
        """The bar's line as plain text (what the terminal shows now)."""
        if not self.p:
            return ""
        import io

        from rich.console import Console

        c = Console(width=self.p.console.width, color_system=None, file=io.StringIO())
        with c.capture() as cap:
            c.print(self.p.make_tasks_table(self.p.tasks))
        return cap.get().rstrip()

    def log(self, msg):
        if self.p:
            self.p.console.print(msg)
        else:
            print(msg, file=sys.stderr)

    def close(self):
        if self.p:
            self.p.stop()
