"""Progress throttling (service.progress) with an injected clock: which reports become lines."""
from __future__ import annotations

import io

from service.progress import ProgressPrinter, Throttle, count_of, stage_key


class Clock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def lines_of(throttle: Throttle, clock: Clock, messages, dt: float) -> list[str]:
    shown = []
    for message in messages:
        if throttle(message):
            shown.append(message)
        clock.now += dt
    return shown


def refs(n: int, name: str = "fit:hog") -> list[str]:
    return [f"{name}: {i}/{n} references" for i in range(1, n + 1)]


def test_stage_key_and_count():
    assert stage_key("fit:hog: 17/200 references") == stage_key("fit:hog: 18/200 references")
    assert stage_key("robot frame 20/200: place 19 via hog") == stage_key("robot frame 40/200: place 7 via sad")
    assert stage_key("fit:hog: 1/200 references") != stage_key("fit:sad: 1/200 references")
    assert count_of("epoch 3/60 loss 0.5") == (3, 60) and count_of("no count") is None and count_of("1/0") is None


def test_a_fast_stage_prints_its_first_and_last_line_only():
    clock = Clock()
    shown = lines_of(Throttle(clock=clock), clock, refs(1000), dt=0.001)  # 1000 references in one second
    assert shown == ["fit:hog: 1/1000 references", "fit:hog: 1000/1000 references"]


def test_a_slow_stage_prints_one_line_per_ten_percent():
    clock = Clock()
    shown = lines_of(Throttle(clock=clock), clock, refs(200), dt=0.5)  # 100 s in all, 10 s per 10 %
    assert len(shown) == 11, shown
    assert shown[0] == "fit:hog: 1/200 references" and shown[-1] == "fit:hog: 200/200 references"
    assert "fit:hog: 20/200 references" in shown and "fit:hog: 100/200 references" in shown


def test_a_stalled_stage_shows_it_is_alive_every_quiet_period():
    clock = Clock()
    throttle = Throttle(clock=clock, quiet_s=30.0)
    shown = lines_of(throttle, clock, [f"fit:net: epoch 1/1000 loss {x}" for x in range(100)], dt=1.0)
    assert len(shown) == 4  # the first, then at 30, 60 and 90 s


def test_the_final_line_is_printed_once_and_a_new_stage_starts_afresh():
    clock = Clock()
    throttle = Throttle(clock=clock)
    assert throttle("fit:sad: 200/200 references") is True
    assert throttle("fit:sad: 200/200 references") is False
    assert throttle("fit:sad: sad fitted in 0.0 s") is True
    assert throttle("fit:hog: 1/200 references") is True
    clock.now += 0.2
    assert throttle("fit:hog: 100/200 references") is False  # 50 %, but within a second of the last line
    clock.now += 1.0
    assert throttle("fit:hog: 120/200 references") is True


def test_fraction_given_by_the_caller_is_used_without_a_count():
    clock = Clock()
    throttle = Throttle(clock=clock)
    shown = []
    for i in range(101):
        if throttle("methods: evaluating", fraction=i / 100):
            shown.append(i)
        clock.now += 0.5
    assert shown == [0, 10, 20, 30, 40, 50, 60, 70, 80, 90, 100], shown


def test_printer_off_a_terminal_prints_the_throttled_lines_with_elapsed_time():
    clock, out = Clock(), io.StringIO()
    say = ProgressPrinter(stream=out, tty=False, clock=clock)
    for message in ["reading the references", *refs(300), "done"]:
        say(message)
        clock.now += 0.001
    text = out.getvalue().splitlines()
    assert len(text) == 4, text
    assert text[0] == "[    0.0s] reading the references" and text[-1].endswith("] done")
    ProgressPrinter(quiet=True, stream=out, tty=False)("nothing")
    assert len(out.getvalue().splitlines()) == 4


def test_printer_on_a_terminal_draws_one_bar_per_stage():
    clock, out = Clock(), io.StringIO()
    say = ProgressPrinter(stream=out, tty=True, clock=clock)
    say("reading the references")
    for message in refs(50):
        say(message)
    for message in refs(20, "fit:sad"):
        say(message)
    say("ready")
    text = out.getvalue()
    assert "fit:hog" in text and "50/50" in text and "20/20" in text and "fit:sad" in text
    assert text.count("reading the references") == 1 and text.rstrip().endswith("ready")
    # a bar is redrawn in place (carriage returns), not one line per reference
    assert len(text.rstrip().split("\n")) == 4, text.split("\n")  # a line, two bars, a line
