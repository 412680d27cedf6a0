"""The progress bar: in place on a terminal, a line per tenth in logs."""

import io

from jaxflip.progress import Progress, format_duration


def test_log_output_is_a_line_per_tenth_plus_the_first_and_last():
    stream = io.StringIO()
    bar = Progress(90, stream=stream)
    for k in range(1, 91):
        bar.update(k, f"t={k / 30:.2f} s  3.0 ms/step")
    bar.close()
    lines = stream.getvalue().splitlines()
    assert "\r" not in stream.getvalue()
    assert len(lines) == 11  # frame 1 (speed after compiling), 10 %, 20 %, ..., 100 %
    assert lines[0].startswith("[....") and "frame 1/90" in lines[0] and "ms/step" in lines[0]
    assert "frame 9/90" in lines[1] and " 10%" in lines[1]
    assert lines[-1].startswith("[####################] 100%  frame 90/90")
    assert lines[-1].endswith("ETA 0:00")


def test_terminal_output_redraws_one_line():
    stream = io.StringIO()
    bar = Progress(4, start=2, stream=stream, tty=True)  # a resumed run: 2 of 4 done
    bar.update(3, "t=0.10 s")
    bar.update(4, "t=0.13 s")
    bar.close()
    text = stream.getvalue()
    assert text.count("\r") == 2 and text.endswith("\n") and text.count("\n") == 1
    assert "frame 3/4" in text and "[###############.....]  75%" in text


def test_durations():
    assert format_duration(5) == "0:05"
    assert format_duration(3725) == "1:02:05"
    assert format_duration(float("nan")) == "?"
