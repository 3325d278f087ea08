"""The one progress renderer (qpsfly.app.progress) on real text streams."""

from __future__ import annotations

import io

from qpsfly.app.progress import Progress, ProgressStyle, WaypointProgress


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_style_follows_the_stream_and_quiet_wins():
    assert Progress(stream=io.StringIO()).style is ProgressStyle.LINES
    assert Progress(stream=_Tty()).style is ProgressStyle.LIVE
    assert Progress(stream=_Tty(), quiet=True).style is ProgressStyle.QUIET


def test_lines_print_each_stage_start_quarters_and_end():
    out = io.StringIO()
    p = Progress("  plan: ", stream=out)
    p("A* from 1 to 2", 0.0)
    for k in range(1, 20):
        p(f"A* {k} expansions", k / 20)
    p("A* done: 20 expansions", 1.0)
    p("timing leg 1/2: T = 3.00 s", 0.5)
    p("timing leg 2/2: T = 4.00 s", 1.0)
    p("A* again", 0.0)  # a finished stage may start over
    lines = out.getvalue().splitlines()
    assert lines[0] == "  plan: A* from 1 to 2 [  0.0%]"
    # 0 %, then the first report in each of the quarters 1..3, then done
    assert [ln.split(" [")[0] for ln in lines[1:4]] == [
        "  plan: A* 5 expansions", "  plan: A* 10 expansions", "  plan: A* 15 expansions"]
    assert lines[4] == "  plan: A* done: 20 expansions [100.0%]"
    assert lines[5].startswith("  plan: timing leg 1/2") and lines[6].startswith(
        "  plan: timing leg 2/2")
    assert lines[7] == "  plan: A* again [  0.0%]"
    assert len(lines) == 8 and "\r" not in out.getvalue()


def test_live_redraws_one_line_and_keeps_finished_stages():
    out = _Tty()
    p = Progress(stream=out)
    p("read", 0.0)
    p("read", 1.0)
    p("expand", 0.0)
    p.close()
    text = out.getvalue()
    assert text == ("\r\033[Kread [  0.0%]" "\r\033[Kread [100.0%]\n"
                    "\r\033[Kexpand [  0.0%]" "\n")
    p.close()  # nothing left open: writes nothing
    assert out.getvalue() == text


def test_quiet_draws_nothing_but_say_still_reports():
    err, out = io.StringIO(), io.StringIO()
    p = Progress(stream=err, quiet=True, out=out)
    p("A*", 0.5)
    p.say("[1/5] terrain")
    assert err.getvalue() == "" and out.getvalue() == "[1/5] terrain\n"


def test_waypoints_start_with_the_mode_label():
    err = io.StringIO()
    bar = WaypointProgress(3, "AUTO", Progress(stream=err))
    for _ in range(4):  # one more than there are: capped
        bar.update(1)
    bar.close()
    lines = err.getvalue().splitlines()
    assert lines[0] == "AUTO: 0/3 waypoints [  0.0%]"
    assert lines[-1] == "AUTO: 3/3 waypoints [100.0%]"
    assert all(ln.startswith("AUTO: ") for ln in lines)
