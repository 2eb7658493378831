"""Creating the session file of a protocol run from its device."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

from softlab.device.base import Device
from softlab.errors import BadInput

if TYPE_CHECKING:  # h5py loads with the first session, not with every protocol
    from softlab.store import ColumnSpec, SessionWriter


def _columns(device: Device, names: list[str]) -> list[ColumnSpec]:
    from softlab.store import ColumnSpec

    units = dict(device.channels)
    specs = []
    for name in names:
        ch = device.rig.channel(name)
        specs.append(ColumnSpec(name, units.get(name, ch.unit), ch.kind, ch.description))
    return specs


def create_session(device: Device, path: str | os.PathLike, protocol: str,
                   params: dict[str, Any], force: bool = False, wire: bool = True,
                   calibration: str = "", chunk_rows: int | None = None) -> SessionWriter:
    """A SessionWriter with the device's channels: sensors in ``samples``, tracker in ``truth``."""
    from softlab.store import SessionWriter, same_file

    source = device.source_file
    if source is not None and (same_file(source, path)
                               or Path(source).resolve() == Path(path).resolve()):
        raise BadInput(f"the output '{path}' is the file being replayed: choose another name")
    truth = set(device.rig.truth_names)
    names = device.channel_names
    streams = {"samples": _columns(device, [n for n in names if n not in truth])}
    truth_names = [n for n in names if n in truth]
    tracker = getattr(device, "tracker", None)
    if tracker is not None:
        # The tracker's frames at its own times; what the board's twin adds on the side (its
        # exact values) goes beside them, row for row with the samples, for scoring only.
        streams["truth"] = _columns(device, tracker.channels)
        if truth_names:
            streams["simulator"] = _columns(device, truth_names)
    elif truth_names:
        streams["truth"] = _columns(device, truth_names)
    info = {
        "kind": device.kind, "board": device.info.board, "firmware": device.info.firmware,
        "protocol": device.info.protocol,
    }
    writer = SessionWriter(
        path, rig_text=device.rig.text, rig_name=device.rig.name, device_url=device.url,
        device_info=info, protocol=protocol, params=params, streams=streams, force=force,
        wire=wire and device.wire.enabled, calibration=calibration, inputs=[source],
        **({"chunk_rows": chunk_rows} if chunk_rows else {}))
    writer.set_attrs("/", channel_units=json.dumps(dict(device.channels)))
    if tracker is not None:
        writer.set_attrs("truth", clock="tracker", tracker_url=tracker.url,
                         description="the tracker's frames at its own times: t on the "
                         "session's clock, seq its frame number, board_time its own clock")
        if truth_names:
            writer.set_attrs("simulator", clock="samples", source="simulator",
                             description="the twin's exact values, row for row with samples: "
                             "for scoring in tests only, never read by a protocol")
    elif truth_names:
        writer.set_attrs("truth", clock="samples", description="ground truth row for row "
                         "with samples (the board's twin adds it on the side)")
    return writer


def phase_windows(events: list[tuple[float, str, dict]], name: str, info: bool = False
                  ) -> list[tuple[float, float, Any]]:
    """(start_s, stop_s, index) of every phase ``name`` in a session's events (its ``index``
    field, else its order); with ``info``, (start_s, stop_s, the phase's fields). A window ends
    at the next phase (or the stop record, or never). The one reader of phase windows: the
    configurations' holds, the contact campaign's references, the I-Support patterns."""
    marks = [(t, kind, fields) for t, kind, fields in events if kind in ("phase", "stop")]
    windows: list[tuple[float, float, Any]] = []
    for i, (t, kind, fields) in enumerate(marks):
        if kind == "phase" and fields.get("name") == name:
            stop = marks[i + 1][0] if i + 1 < len(marks) else math.inf
            windows.append((t, stop, fields if info else int(fields.get("index",
                                                                        len(windows)))))
    return windows
