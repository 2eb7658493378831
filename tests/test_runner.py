"""The runner: step handlers by registration, replies sent back into the plan, labels."""

from __future__ import annotations

import numpy as np
import pytest

from softlab.device import open_device
from softlab.errors import LimitError
from softlab.protocols.runner import (
    Msg,
    Runner,
    acquire,
    check_limits,
    collect,
    command,
    label,
    phase,
    planned_duration,
    settle,
    stop_stream,
    stream,
)
from softlab.protocols.session import create_session
from softlab.store import SessionReader

SIM = "sim://sperling-arm?seed=2&clock=virtual"


def test_a_plan_gets_each_steps_reply(tmp_path):
    seen = {}

    def plan():
        yield stream(100.0)
        reading = yield acquire(0.5)
        seen["first"] = reading
        yield command("targets", 40, 0, 0)
        seen["settled"] = yield settle([40, 0, 0], 2.0, 0.1, 6.0, label="pull")
        seen["window"] = yield acquire(0.2, samples=True)
        yield stop_stream()

    with open_device(SIM) as dev:
        session = create_session(dev, tmp_path / "r.h5", "test", {})
        result = Runner(dev, session).run(plan())
    assert result.exit_status == "ok", result
    first = seen["first"]
    assert first.batch is None and np.isfinite(first["stretch1"])
    assert first["count1"] == 0.0
    info = seen["settled"]
    assert info["reached"] and abs(info["counts"][0] - 40) <= 2 and info["label"] == "pull"
    window = seen["window"]
    assert len(window.batch) == 20  # 0.2 s at 100 Hz, the step's own samples
    assert window["count1"] == window.batch.values[-1, dev.channel_names.index("count1")]
    with SessionReader(tmp_path / "r.h5") as reader:
        assert reader.summary()["samples"] == 50 + len(window.batch) + int(
            round(info["after_s"] * 100))


def test_a_registered_step_and_labels(tmp_path):
    calls = []

    def hello(runner, word):
        calls.append((word, runner.state.labels.get("truth")))
        return word.upper()

    def plan():
        yield stream(50.0)
        yield phase("greet")
        yield label(truth="3W")
        calls.append((yield Msg("hello", {"word": "hi"})))
        yield label()
        yield acquire(0.1)
        yield stop_stream()

    with open_device(SIM) as dev:
        session = create_session(dev, tmp_path / "h.h5", "test", {})
        runner = Runner(dev, session)
        runner.register("hello", hello)  # this runner only: there is no global table
        result = runner.run(plan())
        other = create_session(dev, tmp_path / "i.h5", "test", {})
        assert "hello" not in Runner(dev, other).handlers and "settle" in runner.handlers
        other.close("ok", "unused")
    assert result.exit_status == "ok", result
    assert calls == [("hi", "3W"), "HI"]
    assert runner.state.labels == {}


def test_the_runner_holds_no_protocols_handlers_or_state(tmp_path):
    import softlab.protocols.control
    import softlab.protocols.move  # noqa: F401 - importing a protocol registers nothing
    from softlab.protocols import runner as r

    assert not hasattr(r, "register") and not hasattr(r, "_HANDLERS")
    assert set(r.BUILTIN_HANDLERS) == {"phase", "stream", "stop_stream", "acquire", "command",
                                       "checkpoint", "label", "settle"}
    with open_device(SIM) as dev:
        session = create_session(dev, tmp_path / "n.h5", "test", {})
        runner = Runner(dev, session)
        session.close("ok", "unused")
    for name in ("marks", "settles", "outputs", "forward", "point_names", "_dwell"):
        assert not hasattr(runner, name), name
    assert set(runner.handlers) == set(r.BUILTIN_HANDLERS)


def test_whole_plan_checks_and_duration():
    with open_device(SIM) as dev:
        rig = dev.rig
    steps = collect([stream(100.0), command("targets", 40, 0, 0), acquire(1.5),
                     settle([40, 0, 0], 2.0, 0.1, 4.0), acquire(0.5)])
    assert planned_duration(steps) == 6.0
    assert check_limits(steps, rig) == 1
    with pytest.raises(LimitError, match="plan step 1: targets 5000 for 'tendon1' is outside "
                       "its counter_counts limits"):
        check_limits([stream(100.0), command("targets", 5000, 0, 0)], rig)


def test_the_one_plan_check_follows_the_counted_motion_from_the_start_counts():
    """check_limits with start_counts (move, growing-steering): the travel and the speed each
    targets step needs, against the rig's spool (r 5 mm, 298 counts/rev, 6 rad/s: 30 mm/s)."""
    import math

    with open_device(SIM) as dev:
        rig = dev.rig
    per_count = 2 * math.pi * 0.005 / 298  # m of tendon per count
    travel_mm = 300 * per_count * 1000     # 31.6 mm, inside the rig's 40 mm

    def plan(timeout_s):
        return collect([stream(100.0), command("targets", 300, 0, 0),
                        settle([300, 0, 0], 2.0, 0.1, timeout_s, "point 1")])

    assert check_limits(plan(2.0), rig, [0, 0, 0]) == 1  # 15.8 mm/s: within 30 mm/s
    need = travel_mm / 0.5
    with pytest.raises(LimitError, match=rf"point 1: 'tendon1' must move {travel_mm:.1f} mm "
                       rf"within 0.5 s \({need:.1f} mm/s\), faster than its motor's 30.0 mm/s"):
        check_limits(plan(0.5), rig, [0, 0, 0])
    with pytest.raises(LimitError, match=rf"point 1: 'tendon1' would travel {travel_mm:.1f} mm, "
                       r"outside its tendon_travel_m limits \[0, 20\] mm"):
        check_limits(plan(2.0), rig, [0, 0, 0], max_travel_m=0.020)
    assert check_limits(plan(0.5), rig) == 1  # without start counts: the commands alone


def test_an_absurd_plan_is_refused_while_it_is_collected():
    from softlab.errors import BadInput
    from softlab.protocols.runner import MAX_PLAN_STEPS

    def endless():
        while True:
            yield acquire(1.0)

    with pytest.raises(BadInput, match=f"more than {MAX_PLAN_STEPS:,} steps"):
        collect(endless())
