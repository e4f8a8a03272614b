"""`kneectl plot` and `kneectl trials` on a trial written by the telemetry writer."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from kneectl import trials
from kneectl.cli import main
from kneectl.daemon.layout import EVENT, RESULT_ACCEPTED, Command, Event, State
from kneectl.research import FIGURES, plot_trial
from tests.kneectl.daemon.test_telemetry import feed, script, writer


@pytest.fixture
def trial(tmp_path: Path) -> Path:
    w, loop = writer(tmp_path)
    parts = script(
        (0.2, State.READY),
        (0.2, State.ENABLED),
        (5.6, State.RUNNING),
        (0.3, State.ENABLED),
        (0.1, State.READY),
    )
    t0 = float(parts[2]["t_s"][0])
    parts[2]["desired_deg"] = 30 - 30 * np.cos(2 * np.pi * (parts[2]["t_s"] - t0) / 2.8)
    parts[2]["missing"][::500] = 1
    events = np.zeros(4, EVENT)
    events[0] = (t0, Event.COMMAND, Command.GAIT, RESULT_ACCEPTED, State.RUNNING, 0.0)
    events[1] = (t0 + 2.8, Event.GAIT_CYCLE, 1, 0.01, 0, 0.0)
    events[2] = (t0 + 5.6, Event.GAIT_CYCLE, 2, 0.01, 0, 0.0)
    events[3] = (t0 + 5.6, Event.MOTION_DONE, 3, 0.0, 0, 0.0)
    w.note_request("gait", {"speed_kph": 1.0, "cycles": 2}, 2.8)
    feed(w, loop, parts)
    w.note_events(events)
    w.close()
    (found,) = trials.list_trials(tmp_path)
    return found.base.with_suffix(".parquet")


@pytest.mark.parametrize("fmt", ["png", "svg"])
def test_plot_writes_every_figure(trial: Path, tmp_path: Path, fmt: str) -> None:
    paths = plot_trial(trial, tmp_path / "fig", fmt, 60)
    assert [p.name.rsplit("-", 1)[1] for p in paths] == [f"{f}.{fmt}" for f in FIGURES]
    assert all(p.stat().st_size > 1000 for p in paths)


def test_every_figure_has_the_runs_identity_a_legend_and_units(
    trial: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from matplotlib.figure import Figure

    saved: list[Figure] = []
    real = Figure.savefig

    def savefig(self: Figure, *args: Any, **kwargs: Any) -> None:
        saved.append(self)
        real(self, *args, **kwargs)

    monkeypatch.setattr(Figure, "savefig", savefig)
    plot_trial(trial, tmp_path / "fig", "png", 40)
    assert len(saved) == len(FIGURES)
    for fig in saved:
        titles = [fig.get_suptitle()] + [ax.get_title() for ax in fig.axes]
        title = " ".join(titles)
        assert trial.stem in title and "1 km/h" in title and "kneectl 0." in title, title
        for ax in fig.axes:
            assert ax.get_legend() is not None, (title, ax.get_ylabel())
            assert "(" in ax.get_ylabel(), ax.get_ylabel()  # a unit
            assert not ax.get_xlabel() or "(" in ax.get_xlabel(), ax.get_xlabel()


def test_plot_and_trials_commands(
    trial: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["plot", str(trial.parent), "--out", str(tmp_path / "f"), "--dpi", "50"]) == 0
    assert len(list((tmp_path / "f").glob("*.png"))) == len(FIGURES)
    assert main(["trials", "--dir", str(trial.parent)]) == 0
    out = capsys.readouterr().out
    assert "1 trials in" in out and "gaits 1 (2 cycles" in out and "end: disable" in out
    assert main(["plot", str(tmp_path / "nothing.parquet")]) == 2
