"""Regenerate the small recordings in ``data/replays`` (``make replays``).

They are real sessions of the simulated sperling-arm in virtual time, so they are
deterministic: the tests replay them (sample- and wire-level) and check that what they decode
matches what is stored. Run ``python -m softlab.replays [DIR]``.
"""

from __future__ import annotations

import sys
from pathlib import Path

from softlab.device import open_device
from softlab.protocols import configurations
from softlab.protocols.runner import Runner, acquire, command, phase, stop_stream, stream
from softlab.protocols.session import create_session
from softlab.rigs import DATA_DIR

REPLAYS = {
    # name: (device URL, description, plan factory)
    "sperling-arm-idle": (
        "sim://sperling-arm?seed=7&clock=virtual",
        "2 s at 100 Hz, motors still",
        lambda: [phase("record"), stream(100), acquire(2.0), stop_stream()],
    ),
    "sperling-arm-pull": (
        "sim://sperling-arm?seed=8&clock=virtual",
        "4 s at 100 Hz: tendon 1 pulled for 1.5 s, released for 1.5 s, then still",
        lambda: [phase("pull"), stream(100), command("speeds", 0.6, 0.0, 0.0), acquire(1.5),
                 phase("release"), command("speeds", -0.6, 0.0, 0.0), acquire(1.5),
                 phase("still"), command("speeds", 0.0, 0.0, 0.0), acquire(1.0),
                 stop_stream()],
    ),
    "lvpcc-joint-configs": (
        "sim://lvpcc-joint?seed=3&clock=virtual",
        "4 of protocols/lvpcc-56.toml's loaded configurations (settle 0.4 s, hold 0.4 s) at "
        "100 Hz, realistic sensor noise",
        lambda: configurations.replay_plan(),
    ),
}


def generate(folder: Path) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for name, (url, description, make_plan) in REPLAYS.items():
        path = folder / f"{name}.h5"
        with open_device(url) as device:
            session = create_session(device, path, "record", {"description": description},
                                     force=True, chunk_rows=256)
            result = Runner(device, session).run(make_plan())
        if result.exit_status != "ok":
            raise SystemExit(f"{name}: {result.reason}")
        written.append(path)
        print(f"{path}: {result.samples} samples ({description})")
    return written


if __name__ == "__main__":
    generate(Path(sys.argv[1]) if len(sys.argv) > 1 else DATA_DIR / "replays")
