"""The progress line of long runs: runs done, runs a second and the time left, drawn the
same for either executor."""

import io
import time

from rich.console import Console

from uavfusion.pipeline.progress import Bar


def test_the_line_shows_runs_done_the_rate_and_an_eta():
    console = Console(file=io.StringIO(), width=120, force_terminal=True)
    bar = Bar(True, 10, "exp-1", unit="runs", console=console)
    try:
        assert "0/10 runs" in bar.text() and "- runs/s" in bar.text()
        for _ in range(4):
            time.sleep(0.05)
            bar.advance()
        line = bar.text()
    finally:
        bar.close()
    assert line.startswith("exp-1") and "4/10 runs" in line
    rate = float(line.split(" runs/s")[0].rsplit(" ", 1)[1])
    assert 2 < rate < 100  # 4 runs in about 0.2 s
    eta = line.split("eta ")[1].split()[0]  # h:mm:ss
    assert eta.count(":") == 2 and eta != "-:--:--"


def test_a_run_on_either_executor_draws_its_progress(tmp_path):
    from conftest import tiny_experiment

    from uavfusion.datasets.store import Store
    from uavfusion.pipeline.experiment import load_experiment
    from uavfusion.pipeline.montecarlo import run_experiment

    exp = load_experiment(tiny_experiment(tmp_path, seeds=1))
    for kind in ("local", "dask"):
        out = io.StringIO()
        console = Console(file=out, width=120, force_terminal=True, color_system=None)
        rep = run_experiment(exp, Store(tmp_path / kind), workers=1, executor_kind=kind,
                             console=console)
        assert len(rep.done) == 2 and not rep.failed
        text = out.getvalue()
        assert "2/2 runs" in text and "runs/s" in text and "eta" in text, kind
