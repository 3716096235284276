"""What the command line shows: grouped --help, progress and summaries that are plain text (no
control codes) when not on a terminal, unknown progress events ignored, and exit codes."""

from __future__ import annotations

import io
import re
import sys

import click
import pytest
from click.testing import CliRunner

from weakrect.cli import main, ui
from weakrect.cli import preprocess as cli_preprocess
from weakrect.cli.preprocess import PreprocessProgress, print_summary, workers_text
from weakrect.cli.train import TrainProgress
from weakrect.preprocess import PreprocessConfig
from weakrect.preprocess.config import ExecutionConfig

FAST_ARGS = ["--every", "1", "--unit-size", "2", "--size", "160x128", "--min-matches", "40", "--min-inliers", "30"]
ANSI = re.compile(r"\x1b\[|\x1b\]|\r")
SUMMARY_TIME = re.compile(r"elapsed \d+\.\d s: (\d+) pairs processed, \d+\.\d pairs/s")


class FakeTerminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def headings(help_text: str) -> list[str]:
    return [line[:-1] for line in help_text.splitlines() if re.fullmatch(r"[A-Z][\w ]*:", line)]


def test_preprocess_help_lists_options_by_section():
    result = CliRunner().invoke(main, ["preprocess", "--help"], terminal_width=200)
    assert result.exit_code == 0, result.output
    assert headings(result.output) == [
        "Input",
        "Matching",
        "Pose",
        "Rectification",
        "Filter",
        "Output",
        "Execution",
        "Configuration",
        "Other options",
    ]
    sections = dict(re.findall(r"^([A-Z]\w*):\n((?:  .*\n?)+)", result.output, re.M))
    assert "--every" in sections["Input"] and "--intrinsics" in sections["Input"]
    assert "--ratio" in sections["Matching"] and "--max-error-px" in sections["Pose"]
    assert "--size WxH" in sections["Rectification"] and "--min-inliers" in sections["Filter"]
    assert "--compression" in sections["Output"] and "--jobs" in sections["Execution"]
    assert "[execution.jobs; default: -1]" in sections["Execution"]


def test_train_and_experiment_help_have_their_own_sections():
    runner = CliRunner()
    train_help = runner.invoke(main, ["train", "--help"], terminal_width=200).output
    assert headings(train_help) == [
        "Run",
        "Data",
        "Model",
        "Loss",
        "Optimisation",
        "Runtime",
        "Configuration",
        "Other options",
    ]
    experiment_help = runner.invoke(main, ["experiment", "--help"], terminal_width=200).output
    assert headings(experiment_help) == ["Arms", "Training", "Data", "Runtime", "Other options"]


@pytest.mark.parametrize("command", sorted(main.commands))
def test_every_command_help_works(command):
    result = CliRunner().invoke(main, [command, "--help"])
    assert result.exit_code == 0, result.output
    assert f"Usage: main {command}" in result.output or f"Usage: weakrect {command}" in result.output
    params = [p for p in main.commands[command].params if isinstance(p, click.Option)]
    for param in params:  # every option is listed somewhere
        assert param.opts[-1] in result.output


def test_train_on_a_folder_that_is_not_a_dataset_exits_2(tmp_path):
    (tmp_path / "frames").mkdir()
    (tmp_path / "frames" / "a.png").write_bytes(b"")
    result = CliRunner().invoke(main, ["train", str(tmp_path / "frames"), "--out", str(tmp_path / "run")])
    assert result.exit_code == 2, result.output
    assert result.output.count("error:") == 1 and "is not a weakrect dataset" in result.output
    assert "weakrect preprocess" in result.output and "Traceback" not in result.output
    assert not (tmp_path / "run").exists()


def test_preprocess_prints_a_plain_summary_with_time_and_rate(small_synthetic, tmp_path):
    runner = CliRunner()
    args = ["preprocess", str(small_synthetic["dir"]), str(tmp_path / "ds"), *FAST_ARGS, "--jobs", "1"]
    result = runner.invoke(main, args)
    assert result.exit_code == 0, result.output
    assert not ANSI.search(result.output), repr(result.output)
    out = result.stdout
    lines = out.splitlines()
    assert lines[0].split()[:6] == ["sequence", "frames", "keys", "pairs", "kept", "dropped"]
    assert set(lines[1]) == {"-"}
    total = next(line for line in lines if line.startswith("total")).split()
    candidates, kept = int(total[3]), int(total[4])
    assert candidates > 0 and int(total[5]) == candidates - kept
    assert f"kept {kept} of {candidates} candidate pairs" in out
    timing = SUMMARY_TIME.search(out)
    assert timing and int(timing.group(1)) == candidates, out
    assert "in this process" in out

    again = runner.invoke(main, args)  # every unit is reused: nothing processed, the rate says so
    assert again.exit_code == 0, again.output
    timing = SUMMARY_TIME.search(again.stdout)
    assert timing and int(timing.group(1)) == 0 and f"{candidates} reused from an earlier run" in again.stdout


def test_preprocess_that_keeps_no_pair_fails_after_its_summary(small_synthetic, tmp_path):
    """Every pair rejected: the summary says why, then one error and exit 1 (a script must not go on
    to train on it); an input that forms no candidate pair at all is bad input, exit 2."""
    runner = CliRunner()
    strict = ["preprocess", str(small_synthetic["dir"]), str(tmp_path / "ds"), *FAST_ARGS, "--jobs", "1"]
    result = runner.invoke(main, [*strict, "--min-inliers", "100000"])
    assert result.exit_code == 1, result.output
    total = next(line for line in result.stdout.splitlines() if line.startswith("total")).split()
    candidates = int(total[3])
    assert candidates > 0 and int(total[4]) == 0 and int(total[5]) == candidates
    assert result.output.count("error:") == 1 and "Traceback" not in result.output
    assert f"no pair was kept: all {candidates} candidate pairs were rejected" in result.output
    assert (tmp_path / "ds" / "manifest.json").is_file()  # complete, and empty

    short = runner.invoke(main, ["preprocess", str(small_synthetic["dir"]), str(tmp_path / "ds2"), "--every", "100"])
    assert short.exit_code == 2, short.output
    assert short.output.count("error:") == 1 and "no candidate pairs: every sequence was skipped" in short.output


def test_preprocess_ignores_progress_events_it_does_not_know(small_synthetic, tmp_path, monkeypatch):
    real = cli_preprocess.preprocess
    seen = []

    def with_new_events(*args, progress, **kwargs):
        def relay(event, **info):
            seen.append(event)
            if event == "plan":
                progress("poses", sequence="room", done=1, total=5)
                progress("graph", sequence="room", edges=7, inconsistent=["a", "b"])
            progress(event, **info)
            progress("something-new")

        return real(*args, progress=relay, **kwargs)

    monkeypatch.setattr(cli_preprocess, "preprocess", with_new_events)
    args = ["preprocess", str(small_synthetic["dir"]), str(tmp_path / "ds"), *FAST_ARGS, "--jobs", "1"]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    assert {"plan", "unit", "done"} <= set(seen)
    assert SUMMARY_TIME.search(result.stdout) and not ANSI.search(result.output)


def test_progress_renderers_ignore_unknown_events_and_missing_fields(monkeypatch):
    err = io.StringIO()
    monkeypatch.setattr(sys, "stderr", err)
    display = ui.ProgressDisplay(enabled=True, interval=0.0)
    bar = PreprocessProgress(display)
    with display:
        bar("graph", edges=3)
        bar("plan", units=2, reused_units=0, pairs=6, reused_pairs=0, sequences=1, feature_frames=4)
        bar("poses")
        bar("features", frames=4, sequence="room")
        bar("unit", candidate_pairs=3, kept_pairs=2)
        bar("unit")  # fields missing: counted as nothing
        bar("done", manifest={})
    assert (bar.processed, bar.kept, bar.units_done) == (3, 2, 2)
    assert "pairs  3/6 (50%)  kept 2, units 2/2" in err.getvalue() and not ANSI.search(err.getvalue())

    train = TrainProgress()
    for event, info in [
        ("warmup", {}),
        ("start", {"step": 0, "total": 2}),
        ("step", {"step": 1, "loss": 0.5, "logged": True}),
        ("lr", {"value": 1e-4}),
        ("checkpoint", {"step": 1}),
        ("step", {"step": 2, "loss": 0.25, "logged": False}),
        ("end", {"step": 2}),
    ]:
        train(event, **info)
    text = err.getvalue()
    assert "train  1/2 (50%)  loss 0.5000, " in text and "loss 0.2500" not in text  # plain: logged steps only
    assert not ANSI.search(text)


def _manifest() -> dict:
    rejected = {"too_few_matches": 1, "low_parallax": 0, "some_new_reason": 2}
    seq = {
        "name": "room",
        "frames": 6,
        "key_frames": 6,
        "candidate_pairs": 10,
        "kept_pairs": 7,
        "rejected": rejected,
        "skipped": None,
        "corrupt_frames": [],
    }
    totals = {k: seq[k] for k in ("frames", "key_frames", "candidate_pairs", "kept_pairs", "rejected")}
    return {"sequences": [seq], "totals": totals, "shards": ["a.h5"], "hints": ["take fewer pairs"]}


def test_summary_shows_only_the_reasons_that_dropped_pairs(monkeypatch):
    out = io.StringIO()
    monkeypatch.setattr(sys, "stdout", out)
    print_summary(_manifest(), elapsed=2.0, processed=10, workers="2 workers (all cores)")
    text = out.getvalue()
    assert text.splitlines()[0].split() == ["sequence", "frames", "keys", "pairs", "kept", "dropped", "matches"] + [
        "some_new_reason"
    ]
    assert "parallax" not in text and "matches = too few GMS matches" in text
    assert "elapsed 2.0 s: 10 pairs processed, 5.0 pairs/s; 2 workers (all cores)" in text
    assert "hint: take fewer pairs" in text and not ANSI.search(text)


def test_summary_is_styled_on_a_terminal(monkeypatch):
    monkeypatch.delenv("NO_COLOR", raising=False)
    monkeypatch.delenv("TTY_COMPATIBLE", raising=False)
    monkeypatch.setenv("TERM", "xterm-256color")
    out = FakeTerminal()
    monkeypatch.setattr(sys, "stdout", out)
    print_summary(_manifest(), elapsed=1.0, processed=10)
    assert "\x1b[" in out.getvalue() and "pairs/s" in out.getvalue()


def test_jobs_default_to_every_core():
    assert ExecutionConfig().jobs == -1 and PreprocessConfig().execution.jobs == -1
    assert workers_text(ExecutionConfig(jobs=1)) == "in this process"
    assert workers_text(ExecutionConfig(jobs=3)) == "3 workers"
    assert workers_text(ExecutionConfig(backend="sequential", jobs=4)) == "in this process"
    # a run with fewer tasks than --jobs starts only as many workers as it has tasks, and says so
    assert workers_text(ExecutionConfig(jobs=4), ran=3) == "3 workers (one per task)"
    assert workers_text(ExecutionConfig(jobs=4), ran=1) == "in this process (one task)"
    assert workers_text(ExecutionConfig(jobs=3), ran=3) == "3 workers"
    result = CliRunner().invoke(main, ["preprocess", "in", "out", "--print-config"])
    assert result.exit_code == 0 and "jobs = -1" in result.output
    result = CliRunner().invoke(main, ["preprocess", "in", "out", "--jobs", "0"])
    assert result.exit_code == 2 and "--jobs (execution.jobs) must be >= 1, or -1 for one per core" in result.output


def test_an_interrupt_hint_is_worded_from_what_the_work_left(tmp_path):
    """train's hint names the checkpoint only when one was written (it used to name one regardless)."""
    import click
    from click.testing import CliRunner

    from weakrect.cli.app import WeakrectGroup

    last = tmp_path / "last.pt"

    @click.group(cls=WeakrectGroup)
    def group():
        pass

    @group.command()
    @click.pass_context
    def work(ctx):
        ctx.meta["interrupt_hint"] = lambda: f"kept {last}" if last.is_file() else "nothing kept yet"
        raise KeyboardInterrupt

    r = CliRunner().invoke(group, ["work"])
    assert r.exit_code == 130 and "nothing kept yet" in r.output
    last.write_text("x")
    r = CliRunner().invoke(group, ["work"])
    assert r.exit_code == 130 and f"kept {last}" in r.output


def test_a_resumed_runs_pairs_line_counts_the_reused_pairs_kept(monkeypatch):
    """The line showed ``pairs 9/9 kept 1`` for a run that ends with 5 kept: the reused units' kept
    pairs were left out."""
    err = io.StringIO()
    monkeypatch.setattr(sys, "stderr", err)
    display = ui.ProgressDisplay(enabled=True, interval=0.0)
    bar = PreprocessProgress(display)
    with display:
        bar("plan", units=3, reused_units=2, pairs=9, reused_pairs=6, reused_kept=4, sequences=1, feature_frames=0)
        bar("unit", candidate_pairs=3, kept_pairs=1)
    assert bar.kept == 5 and "pairs  9/9 (100%)  kept 5, units 3/3" in err.getvalue(), err.getvalue()


def test_execution_settings_the_backend_ignores_are_warned_about(small_synthetic, tmp_path, caplog):
    from conftest import FAST_ARGS

    args = ["preprocess", str(small_synthetic["dir"]), str(tmp_path / "ds"), *FAST_ARGS]
    with caplog.at_level("WARNING", logger="weakrect"):
        r = CliRunner().invoke(main, [*args, "--backend", "sequential", "--jobs", "4", "--scheduler", "tcp://h:1"])
    assert r.exit_code == 0, r.output
    assert "--jobs 4 is ignored" in caplog.text and "--scheduler tcp://h:1 is ignored" in caplog.text
