"""``softlab record``: stream a rig's channels into a session file."""

from __future__ import annotations

import os
from collections.abc import Iterable, Iterator

from softlab.device.base import Device
from softlab.errors import BadInput
from softlab.params import check
from softlab.params import record as declared_params
from softlab.protocols.files import ProtocolSpec
from softlab.protocols.runner import (
    Msg,
    Runner,
    RunResult,
    Subscriber,
    acquire,
    command,
    phase,
    stop_stream,
    stream,
)
from softlab.protocols.session import create_session


def plan(duration_s: float, rate_hz: float) -> Iterator[Msg]:
    """Stream at ``rate_hz`` for ``duration_s`` seconds."""
    yield phase("record", duration_s=duration_s, rate_hz=rate_hz)
    yield stream(rate_hz)
    yield acquire(duration_s)
    yield stop_stream()


#: The record protocol, declared (its parameters, softlab.params.record, are the command's
#: --duration and --rate).
RECORD = ProtocolSpec("record", declared_params.RECORD, "stream every channel into a session",
                      plan=lambda p, rig: plan(p["duration_s"], p["rate_hz"]))
DURATION, RATE = RECORD.params["duration_s"], RECORD.params["rate_hz"]


def parameters(sets: dict[str, str] | None = None) -> dict[str, float]:
    """The record protocol's values: its declared defaults and ``--set``."""
    from softlab.protocols.files import declared

    return declared(RECORD, sets).values


def check_parameters(duration_s: float, rate_hz: float) -> None:
    """Judged before anything is opened or sent: finite, in range, a rate the board can run."""
    check(duration_s, DURATION, "--duration")
    check(rate_hz, RATE, "--rate")


def record(device: Device, output: str | os.PathLike, duration_s: float, rate_hz: float,
           force: bool = False, wire: bool = True,
           subscribers: Iterable[Subscriber] = (), calibration=None) -> RunResult:
    """Record ``duration_s`` seconds at ``rate_hz`` from ``device`` into ``output``.

    With a :class:`~softlab.numerics.calibration.Calibration` (checked against the device's rig
    before anything is recorded), the closed session also gets the calibrated lengths (a
    ``calibrated`` stream group) and the calibration itself.
    """
    check_parameters(duration_s, rate_hz)
    if calibration is not None:
        calibration.check_rig(device.rig)
    params = {"duration_s": duration_s, "rate_hz": rate_hz}
    session = create_session(device, output, "record", params, force=force, wire=wire,
                             calibration=calibration.describe() if calibration else "")
    runner = Runner(device, session, subscribers)
    result = runner.run(plan(duration_s, rate_hz))
    if calibration is not None and result.samples:
        from softlab.formats.calibration import add_calibrated_lengths

        add_calibrated_lengths(output, calibration)
    return result


def exercise_plan(duration_s: float, rate_hz: float, n_motors: int,
                  speed: float = 0.5) -> Iterator[Msg]:
    """Record while pulling and releasing each motor in turn, then resting (``softlab demo``).

    ``duration_s`` is split into 2·n_motors + 1 equal parts: pull motor i at ``speed``, release
    it at the same speed (back to where it started), ..., then rest.
    """
    part = duration_s / (2 * n_motors + 1)
    yield phase("record", duration_s=duration_s, rate_hz=rate_hz, exercise=True)
    yield stream(rate_hz)
    zeros = [0.0] * n_motors
    for i in range(n_motors):
        pull = list(zeros)
        pull[i] = speed
        yield phase(f"pull motor {i + 1}")
        yield command("speeds", *pull)
        yield acquire(part)
        pull[i] = -speed
        yield phase(f"release motor {i + 1}")
        yield command("speeds", *pull)
        yield acquire(part)
    yield phase("rest")
    yield command("speeds", *zeros)
    yield acquire(part)
    yield stop_stream()


def record_exercise(device: Device, output: str | os.PathLike, duration_s: float,
                    rate_hz: float, force: bool = False,
                    subscribers: Iterable[Subscriber] = ()) -> RunResult:
    """Record ``duration_s`` seconds while exercising every motor of the rig in turn."""
    check_parameters(duration_s, rate_hz)
    n_motors = len([a for a in device.rig.actuators if "speed_fraction" in a.limits])
    if n_motors == 0:
        raise BadInput(f"rig '{device.rig.name}' has no motors to exercise")
    params = {"duration_s": duration_s, "rate_hz": rate_hz, "exercise": "pull and release "
              "each motor in turn at half speed"}
    session = create_session(device, output, "record", params, force=force)
    return Runner(device, session, subscribers).run(exercise_plan(duration_s, rate_hz, n_motors))
