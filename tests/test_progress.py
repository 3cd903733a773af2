"""Progress bars: on a terminal only, off with --no-progress, advanced by the long commands."""
import io
import sys

import pytest

from n2n.cli import main
from n2n.parallel import run_jobs
from n2n.progress import NO_BAR, progress_bar, shows
from fixtures import Counting


class Terminal(io.StringIO):
    """A stderr that says it is a terminal."""

    def isatty(self) -> bool:
        return True


def _square(x: int) -> int:
    return x * x


def test_a_bar_shows_on_a_terminal_only_and_never_with_no_progress(monkeypatch, capsys):
    assert not shows(True)                      # pytest's captured stderr is no terminal
    with progress_bar("job", 3) as bar:
        assert bar is NO_BAR and not bar.shown
        bar.advance()                           # a no-op, not an error
    assert capsys.readouterr().err == ""
    term = Terminal()
    monkeypatch.setattr(sys, "stderr", term)
    assert shows(True) and not shows(False)
    with progress_bar("job", 3, enabled=False) as bar:
        assert not bar.shown
    assert term.getvalue() == ""
    with progress_bar("job", 2) as bar:
        assert bar.shown
        bar.advance(2)
    drawn = term.getvalue()
    assert "job" in drawn and "2/2" in drawn and "eta" in drawn
    term.seek(0), term.truncate()
    with progress_bar("timed", 1, steady=True) as bar:  # no refresh thread: drawn on each change
        bar.advance()
    assert "1/1" in term.getvalue()


def test_run_jobs_draws_its_bar_on_a_terminal_unless_told_not_to(monkeypatch):
    term = Terminal()
    monkeypatch.setattr(sys, "stderr", term)
    assert list(run_jobs(_square, [1, 2, 3], 1, False, "synth")) == [1, 4, 9]
    assert term.getvalue() == ""
    assert list(run_jobs(_square, [1, 2, 3], 1, True, "synth")) == [1, 4, 9]
    assert "synth" in term.getvalue() and "3/3" in term.getvalue()


@pytest.mark.parametrize("flags, terminal, drawn", [([], True, True), (["--no-progress"], True, False),
                                                    ([], False, False)])
def test_sim_shows_its_episodes_only_on_a_terminal_without_no_progress(flags, terminal, drawn, monkeypatch, capsys):
    term = Terminal() if terminal else io.StringIO()
    monkeypatch.setattr(sys, "stderr", term)
    args = ["sim", "--expert", "--scenario", "crowd", "--episodes", "2", "--max-time", "0.5", *flags]
    assert main(args) == 0
    assert "closed loop: 2 episode(s)" in capsys.readouterr().out
    assert ("sim expert" in term.getvalue() and "2/2" in term.getvalue()) == drawn


def test_the_closed_loop_advances_a_bar_per_episode():
    from n2n.deploy.closed_loop import run_closed_loop

    bar = Counting()
    run_closed_loop("expert", "crowd,intersection", episodes=2, seed=0, max_time=0.3, bar=bar)
    assert bar.done == 4 and bar.texts == ["sim expert"]


def test_data_synth_and_narrate_draw_their_bars_on_a_terminal_only(tmp_path, monkeypatch, capsys):
    out = tmp_path / "syn"
    synth = ["data", "synth", "--out", str(out), "--episodes-per-scenario", "1", "--max-seconds", "1",
             "--image-size", "24", "32"]
    term = Terminal()
    monkeypatch.setattr(sys, "stderr", term)
    assert main(synth) == 0
    assert "synth" in term.getvalue() and "5/5" in term.getvalue() and "eta" in term.getvalue()
    term.seek(0), term.truncate()
    # a rerun narrates only what is missing: the first narrates 3 frames, the second the rest
    assert main(["data", "narrate", str(out), "--narrator", "template", "--limit", "3", "--no-progress"]) == 0
    assert term.getvalue() == ""
    assert main(["data", "narrate", str(out), "--narrator", "template"]) == 0
    assert "narrate" in term.getvalue() and "eta" in term.getvalue()
    assert "3 frame(s) narrated now" in capsys.readouterr().out


def test_attention_counts_loading_choosing_and_mapping_on_a_terminal(tmp_path, monkeypatch, capsys):
    from n2n.models.build import build_student
    from test_evaluate import make_dataset, save_run, tiny_cfg

    cfg = tiny_cfg(make_dataset(tmp_path / "gnm"))
    run = save_run(tmp_path / "run", cfg, build_student(cfg))
    term = Terminal()
    monkeypatch.setattr(sys, "stderr", term)
    args = ["attention", str(run), "--out", str(tmp_path / "fig.png"), "--panel-px", "64", "--device", "cpu"]
    assert main([*args, "--no-progress"]) == 0 and term.getvalue() == ""
    assert main(args) == 0
    assert "attention maps of" in term.getvalue() and "3/3" in term.getvalue()   # load, choose, map
    assert "wrote" in capsys.readouterr().out
