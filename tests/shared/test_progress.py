"""Progress bars on a terminal and in a log (occdiff.shared.progress)."""

from __future__ import annotations

import io
import subprocess
import sys

import pytest
from tqdm import tqdm

from occdiff.shared.progress import LineProgress, is_terminal, progress_bar


class _Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def _check_log(text: str, max_lines: int) -> list[str]:
    """``text`` is plain newline-terminated lines, at most ``max_lines``, no carriage return."""
    assert "\r" not in text
    assert text.endswith("\n")
    lines = text.splitlines()
    assert 1 <= len(lines) <= max_lines, lines
    return lines


def test_many_updates_give_one_line_per_interval():
    clock, out = _Clock(), io.StringIO()
    bar = LineProgress(total=10_000, desc="train", unit="step", file=out, every_s=5.0, clock=clock)
    for i in range(10_000):  # 100 s of fake time
        clock.t = 100.0 + (i + 1) / 100  # exact at every whole second
        bar.update(1)
        bar.set_postfix(loss=f"{1.0 / (i + 1):.4f}")
    bar.close()
    bar.close()  # idempotent
    lines = _check_log(out.getvalue(), max_lines=100 // 5 + 1)
    assert len(lines) == bar.lines
    assert lines[0].startswith("train: 500/10000 step (5%), 100 step/s, 5 s elapsed, loss=")
    assert lines[-1].startswith("train: 10000/10000 step (100%)") and lines[-1].endswith(", done")


def test_a_short_run_writes_one_final_line():
    clock, out = _Clock(), io.StringIO()
    with LineProgress(desc="eval test", unit="cube", file=out, clock=clock) as bar:
        bar.update(7)
        clock.t += 1.0
        bar.set_postfix_str("waiting\rfor 2")
        bar.write("a message\r")
    lines = _check_log(out.getvalue(), max_lines=2)
    assert lines == ["a message ", "eval test: 7 cube, 7 cube/s, 1 s elapsed, waiting for 2, done"]


def test_iterating_and_disabled():
    out = io.StringIO()
    assert list(LineProgress(range(3), desc="x", file=out)) == [0, 1, 2]
    assert _check_log(out.getvalue(), 1)[0].startswith("x: 3/3 it (100%)")
    quiet = io.StringIO()
    with LineProgress(total=5, file=quiet, disable=True) as bar:
        bar.update(5)
        bar.write("not shown")
    assert quiet.getvalue() == ""
    with pytest.raises(ValueError, match="every_s"):
        LineProgress(every_s=0)


def test_the_stream_chooses_the_kind():
    assert isinstance(progress_bar(total=3, file=io.StringIO()), LineProgress)
    bar = progress_bar(total=3, file=_Terminal())
    assert isinstance(bar, tqdm)
    bar.close()
    closed = io.StringIO()
    closed.close()
    assert not is_terminal(closed) and not is_terminal(object())


@pytest.mark.slow
def test_cli_with_a_piped_stderr_writes_plain_lines(tmp_path):
    # a real call site (the dataset generator's bar) with stderr a pipe, as in CI or docker logs
    proc = subprocess.run(
        [sys.executable, "-m", "occdiff", "data", "generate", "--worlds", "3", "--out", str(tmp_path / "d"),
         "--seed", "2", "--cubes-per-world", "3", "--max-poses", "3"],
        capture_output=True, check=True, timeout=120)
    lines = _check_log(proc.stderr.decode(), max_lines=20)  # bytes: text mode would turn '\r' into '\n'
    assert any(ln.startswith("worlds: 3/3 world (100%)") and ln.endswith("done") for ln in lines), lines
