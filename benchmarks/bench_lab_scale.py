"""Issue 23's table ("fast at lab scale"): every figure against its yardstick, in one run.

    python benchmarks/bench_lab_scale.py [--samples 1000000] [--quick]

Each row is measured here, now, beside the yardstick it is judged by (this machine is shared
and noisy: the ratio in one run is what counts):

* ``estimate big.h5 --model all`` on ``--samples`` samples of the lvpcc-joint (a child
  process, end to end; peak memory is the child's maximum resident set), against the target,
  and the same with ``SOFTLAB_ROD_KERNEL=numpy`` (the rod's numpy path) beside it;
* ``models.rod`` estimate + 10-marker backbone, batched over Sorensen & Killpack's noisy session:
  the compiled kernel (where numba imports; its one-time compile measured apart) against the
  numpy path, and the numpy path against the same code one sample per call (the per-sample
  loop);
* ``record`` of ``sim://lvpcc-joint?clock=virtual`` at 500 Hz with the default writer,
  against real time (500 samples/s); ``size``: that recording's bytes per sample with the
  default filter (applied at close) against the uncompressed writer's
  (``softlab.store.COMPRESSION = None``) on the same recording, and the record rate of each;
* ``calibrate -p sperling-cycles`` and ``softlab demo`` on the virtual clock, against real time
  (the protocol's own duration) and the target;
* beside them, the parts batched for those rows against the loops they replaced, in the same
  run: the simulated board's block encoder against the codec's printf loop, the sperling
  arm's closed-form motor runs against its per-step loop, its spline table with the
  basis cached for a repeated point set against the table without, and a block's ``ev``
  with ``np.take`` against fancy indexing; where numba imports, the compiled wire pass
  (the host's decoding, the board's encoding, its compile, a whole recording per CPU
  second with it forced) against the numpy / Python path;
* ``softlab --help`` against ``python -c "import typer, rich"``, and ``record --device
  sim://sperling-arm --duration 0.2`` (real clock) beyond its 0.2 s and the simulated board's
  0.5 s boot, against ``python -c "import typer, rich, numpy, h5py"``: medians of 5 runs,
  the five commands taking turns (and, for scale, that floor with the pydantic that typer
  0.29 imports to check option values whenever a command runs).

Child processes run with ``PYTHONDONTWRITEBYTECODE`` unset (a user's install caches bytecode).
``--quick``: 100,000 samples and shorter recordings (a smoke run, not the issue's figures);
``--only size,startup``: only those rows; ``--before DIR``: the estimate, start-up and demo
rows also run the softlab tree in DIR (``PYTHONPATH``), taking turns with this one, for a
before/after in the same run (the estimate: three turns each, and this tree with the models one
after the other, ``SOFTLAB_ESTIMATE_THREADS=1``, a third command in the turns). Those
rows also give each command's CPU time (user + system, the children's resource usage): on a
loaded machine the wall time is mostly the load.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(HERE))
SOFTLAB = [sys.executable, "-m", "softlab.cli"]
ENV = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
ENV["COLUMNS"] = "120"
SIM_BOOT_S = 0.5


def _hwm_mb(pid: int) -> float:
    """The process's peak resident memory so far (VmHWM of /proc/PID/status), MB."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


#: The CPU seconds (user + system) of the last :func:`child`.
LAST_CPU = {"s": float("nan")}


def child(args: list[str], cwd=ROOT, env: dict | None = None) -> tuple[float, float]:
    """(wall seconds, peak resident MB) of one child process, which must succeed; its CPU
    seconds in ``LAST_CPU["s"]``.

    The peak is the child's own VmHWM (its address space after exec), read every 20 ms until
    it exits (the last reading is at most 20 ms before the end). ``ru_maxrss`` would not do:
    a child started from this process inherits this process's high-water mark at exec.
    """
    with tempfile.TemporaryFile("w+") as log:
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        start = time.perf_counter()
        proc = subprocess.Popen(args, cwd=cwd, env={**ENV, **(env or {})},
                                stdout=subprocess.DEVNULL, stderr=log, text=True)
        peak = float("nan")
        while proc.poll() is None:
            now = _hwm_mb(proc.pid)
            if now == now:
                peak = now if peak != peak else max(peak, now)
            time.sleep(0.02)
        took = time.perf_counter() - start
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        LAST_CPU["s"] = (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime)
        log.seek(0)
        err = log.read()
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(map(str, args))} failed: {err.strip()[-400:]}")
    return took, peak


def child_cpu(args: list[str], cwd=ROOT, env: dict | None = None) -> tuple[float, float]:
    """(wall seconds, CPU seconds: user + system) of one child process, which must succeed.

    The CPU is the change of this process's ``RUSAGE_CHILDREN`` across it (children run one at
    a time, each waited for), so it counts the child and what it waited for, not the watchdog
    a command leaves to end by itself. On a loaded machine a child's wall time is its CPU time
    stretched by its share of the cores; its CPU time moves much less with the load."""
    import resource

    def used() -> float:
        r = resource.getrusage(resource.RUSAGE_CHILDREN)
        return r.ru_utime + r.ru_stime

    start = used()
    took, _ = child(args, cwd=cwd, env=env)
    return took, used() - start


def median_time(args: list[str], runs: int = 3) -> float:
    return statistics.median(child(args)[0] for _ in range(runs))


def row(rows, what, value, unit, yardstick, ratio, target, ok):
    rows.append((what, value, unit, yardstick, ratio, target, ok))


def estimate_rows(rows, folder: Path, samples: int) -> None:
    path = folder / "big.h5"
    # The file is written by a child too: a child forked from a process holding the file's
    # arrays would count them in its own peak memory.
    child([sys.executable, "-c", f"import sys; sys.path.insert(0, {str(HERE)!r}); "
           f"from bench_estimate import big_file; from pathlib import Path; "
           f"big_file(Path({str(path)!r}), {samples})"])
    command = [*SOFTLAB, "estimate", str(path), "--model", "all", "--json"]
    from softlab.models import rod

    # "auto" takes the compiled rod kernel (where numba imports) for this many samples or more
    compiled = (importlib.util.find_spec("numba") is not None
                and samples >= rod.KERNEL_MIN_SAMPLES)
    if compiled:   # the rod kernel in the user's cache (compiled there once), as a user has it
        child([sys.executable, "-c", "import numpy as np; from softlab.models import rod; "
               "rod.KERNEL = 'numba'; rod.estimate(np.full(40, 0.18), np.full(40, 0.18), "
               "np.zeros(40), 0.25, 0.1, 0.75, 0.75)"])
    if BEFORE and compiled:     # the tree before's kernel in the cache too
        child([sys.executable, "-c", "import numpy as np; from softlab.models import rod; "
               "rod.KERNEL = 'numba'; rod.estimate(np.full(40, 0.18), np.full(40, 0.18), "
               "np.zeros(40), 0.25, 0.1, 0.75, 0.75)"], cwd=folder, env=BEFORE)
    # This tree, the models on threads (the default) and one after the other, and with
    # --before the tree before, taking turns (the medians of three each); from the folder, not
    # the checkout (python -m would find the checkout's softlab before PYTHONPATH's).
    turns = {"after": ({}, ROOT), "serial": ({"SOFTLAB_ESTIMATE_THREADS": "1"}, ROOT)}
    if BEFORE:
        turns["before"] = (BEFORE, folder)
    got: dict[str, list] = {k: [] for k in turns}
    for _ in range(3):     # medians of three: a 2-core VM moves 20 % between runs
        for key, (env, cwd) in turns.items():
            t, p = child(command, cwd=cwd, env=env)
            got[key].append((t, LAST_CPU["s"], p))

    def med(key, i):
        return statistics.median(x[i] for x in got[key])

    took, cpu, peak = med("after", 0), med("after", 1), med("after", 2)
    kernel = "compiled rod kernel, from the cache" if compiled else "numpy rod"
    row(rows, f"estimate big.h5 --model all, {samples:,} samples ({kernel})", took, "s",
        "target 10 s", took / 10.0, "<= 10 s", took <= 10.0)
    row(rows, "  its CPU time (user + system)", cpu, "s", f"wall {took:.1f} s", cpu / took, "",
        True)
    row(rows, "  its peak memory", peak, "MB", "target 500 MB", peak / 500.0, "<= 500 MB",
        peak <= 500.0)
    one = med("serial", 0)
    row(rows, "  the models one after the other, no pipeline (SOFTLAB_ESTIMATE_THREADS=1)", one,
        "s", f"default {took:.1f} s", one / took, "", True)
    row(rows, "  its CPU time", med("serial", 1), "s", f"default {cpu:.1f} s",
        med("serial", 1) / cpu, "", True)
    row(rows, "  its peak memory", med("serial", 2), "MB", f"default {peak:.0f} MB",
        med("serial", 2) / peak, "", True)
    if BEFORE:
        was, was_cpu, was_peak = med("before", 0), med("before", 1), med("before", 2)
        row(rows, "  the tree before (--before, taking turns)", was, "s", f"this tree {took:.1f} s",
            took / was, "", True)
        row(rows, "  the tree before, CPU time", was_cpu, "s", f"this tree {cpu:.1f} s",
            cpu / was_cpu, "", True)
        row(rows, "  the tree before, peak memory", was_peak, "MB", f"this tree {peak:.0f} MB",
            peak / was_peak, "", True)
    if compiled:   # the same, the kernel compiled in the process (the cache off)
        c_took, c_peak = child(command, env={"SOFTLAB_ROD_KERNEL_CACHE": "0"})
        c_cpu = LAST_CPU["s"]
        row(rows, "  the same, kernel compiled (SOFTLAB_ROD_KERNEL_CACHE=0)", c_took, "s",
            f"default {took:.1f} s", c_took / took, "", True)
        row(rows, "  its CPU time", c_cpu, "s", f"default {cpu:.1f} s", c_cpu / cpu, "", True)
        row(rows, "  its peak memory", c_peak, "MB", f"default {peak:.0f} MB", c_peak / peak,
            "", True)
    # The same with the rod on its numpy path (the compiled kernel is softlab[fast]'s).
    numpy_took, numpy_peak = child(command, env={"SOFTLAB_ROD_KERNEL": "numpy"})
    numpy_cpu = LAST_CPU["s"]
    row(rows, "  the same, SOFTLAB_ROD_KERNEL=numpy", numpy_took, "s", f"default {took:.1f} s",
        numpy_took / took, "", True)
    row(rows, "  its CPU time", numpy_cpu, "s", f"default {cpu:.1f} s", numpy_cpu / cpu, "",
        True)
    row(rows, "  its peak memory", numpy_peak, "MB", f"default {peak:.0f} MB", numpy_peak / peak,
        "", True)


def _compile_seconds() -> float:
    """Seconds of the rod kernel's first call in a child with the cache off (the compile)."""
    probe = ("import time; start = time.perf_counter(); import numpy as np; "
             "from softlab.models import rod; rod.KERNEL = 'numba'; "
             "e = rod.estimate(np.full(64, 0.18), np.full(64, 0.18), np.zeros(64), 0.25, 0.1, "
             "0.75, 0.75); rod.backbone(e, 0.25, np.arange(1, 11) / 10); "
             "print(time.perf_counter() - start)")
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                          check=True, cwd=ROOT,
                          env={**ENV, "SOFTLAB_ROD_KERNEL_CACHE": "0"})
    return float(done.stdout.split()[-1])


def rod_rows(rows) -> None:
    from bench_estimate import PROTOCOL, synthetic

    from softlab.device.sim.lvpcc_joint import LVPCCJoint
    from softlab.models import rod
    from softlab.protocols import configurations as conf
    from softlab.rigs import load_rig

    rig = load_rig("lvpcc-joint")
    plant = LVPCCJoint(rig, np.random.default_rng(0), noise=0)
    rows_ = plant.shape_values(conf.draw_efforts(conf.load_spec(PROTOCOL), rig))
    data, _, _ = synthetic(rig, rows_, 200, 1.0)
    g = rig.geometry
    h, r, p1, p2 = (g[k] for k in ("length_m", "sensor_offset_m", "sensor1_fraction_ratio",
                                   "sensor2_fraction_ratio"))
    fractions = np.array(g["marker_positions_m"]) / h
    m1, m2, al = data["string_length1"], data["string_length2"], data["tip_angle"]

    used = {}

    def rate(kernel: str, clock=time.perf_counter) -> float:
        rod.KERNEL = kernel
        best = np.inf
        for _ in range(3):
            start, cpu = clock(), time.process_time()
            e = rod.estimate(m1, m2, al, h, r, p1, p2)
            rod.backbone(e, h, fractions)
            if clock() - start < best:
                best = clock() - start
                used[kernel] = (time.process_time() - cpu) / best    # cores busy, on average
        return len(m1) / best

    def cpu_rate(kernel: str) -> float:
        """Samples per CPU second on one thread (the kernel's blocks held to one): what a
        loaded machine's wall clock hides."""
        threads = rod.KERNEL_BLOCK
        rod.KERNEL_BLOCK = 1 << 40
        try:
            return rate(kernel, time.process_time)
        finally:
            rod.KERNEL_BLOCK = threads

    chosen = rod.KERNEL
    try:
        numpy_rate = rate("numpy")
        picks = np.linspace(0, len(m1) - 1, 200).astype(int)
        start = time.perf_counter()
        for i in picks:
            rod.backbone(rod.estimate(m1[i], m2[i], al[i], h, r, p1, p2), h, fractions)
        loop = len(picks) / (time.perf_counter() - start)
        compiled = importlib.util.find_spec("numba") is not None
        if compiled:
            rod.KERNEL = "numba"        # the first call: from the user's cache, measured apart
            start = time.perf_counter()
            rod.backbone(rod.estimate(m1[:64], m2[:64], al[:64], h, r, p1, p2), h, fractions)
            load_s = time.perf_counter() - start
            compile_s = _compile_seconds()
            kernel_rate = rate("numba")
            kernel_cores = used["numba"]
            kernel_cpu, numpy_cpu = cpu_rate("numba"), cpu_rate("numpy")
    finally:
        rod.KERNEL = chosen
    if compiled:
        row(rows, f"models.rod estimate + backbone, batched ({len(m1):,}), compiled kernel",
            kernel_rate, "samples/s", f"numpy path {numpy_rate:,.0f}/s",
            kernel_rate / numpy_rate, ">= 200,000/s", kernel_rate >= 2e5)
        row(rows, f"  its cores busy (CPU s over wall s; {rod._threads(len(m1))} threads, "
            f"load {os.getloadavg()[0]:.1f})", kernel_cores, "", "", float("nan"), "", True)
        row(rows, "  the same per CPU second, one thread", kernel_cpu, "samples/s",
            f"numpy path {numpy_cpu:,.0f}/s", kernel_cpu / numpy_cpu, "", True)
        row(rows, "  the kernel's compile, once per cache (numba import included)", compile_s,
            "s", "", float("nan"), "", True)
        row(rows, "  the kernel's first call in a process, from the user's cache", load_s, "s",
            f"compile {compile_s:.1f} s", load_s / compile_s, "", True)
    row(rows, f"models.rod estimate + backbone, batched ({len(m1):,}), numpy path", numpy_rate,
        "samples/s", f"per-sample loop {loop:,.0f}/s", numpy_rate / loop, ">= 200,000/s",
        numpy_rate >= 2e5)


def _record(folder: Path, label: str, seconds: float, setting,
            lines: bool | None = None,
            url: str = "sim://lvpcc-joint?clock=virtual&seed=3") -> tuple[int, float, int]:
    """(samples, seconds, file bytes) of one recording of the lvpcc-joint at 500 Hz, virtual
    clock, with ``store.COMPRESSION = setting`` (and ``store.WIRE_LINES = lines`` unless
    None); the seconds include the close (where the compressed copy is made). ``url``: the
    device (a ``replay://`` of an earlier recording: the host's side alone)."""
    from softlab import store
    from softlab.device import open_device
    from softlab.protocols.record import record

    chosen = store.COMPRESSION, store.WIRE_LINES
    store.COMPRESSION = setting
    if lines is not None:
        store.WIRE_LINES = lines
    try:
        path = folder / f"rec-{label}.h5"
        with open_device(url) as dev:
            start = time.perf_counter()
            result = record(dev, path, seconds, 500.0, force=True)
            took = time.perf_counter() - start
    finally:
        store.COMPRESSION, store.WIRE_LINES = chosen
    return result.samples, took, path.stat().st_size


def record_rows(rows, folder: Path, seconds: float) -> None:
    from softlab import store

    n, took, _ = _record(folder, "default", seconds, store.COMPRESSION)  # the default writer
    rate = n / took
    row(rows, f"record sim://lvpcc-joint?clock=virtual, 500 Hz, {seconds:g} s", rate,
        "samples/s", "real time 500/s", rate / 500.0, ">= 100,000/s", rate >= 1e5)
    # The host's side alone: the same recording again from a wire replay of that file (its
    # bytes decoded as they came; no plant, no board), with the compressed copy at close and
    # without it
    replay = f"replay://{folder / 'rec-default.h5'}?clock=virtual&level=wire"
    for setting, what in ((store.COMPRESSION, "its host's side alone: the same from a wire "
                           "replay of it (no plant, no board)"),
                          (None, "  the same, no compressed copy at close")):
        n2, took2, _ = _record(folder, f"again-{setting is None}", seconds, setting, url=replay)
        row(rows, f"  {what}", n2 / took2, "samples/s", "real time 500/s", n2 / took2 / 500.0,
            "", True)
    encoder_row(rows)
    if importlib.util.find_spec("numba") is not None:
        wire_rows(rows, folder, seconds)


def _record_child(folder: Path, seconds: float, kernel: str) -> float:
    """CPU seconds of one ``record`` (seed 3, the default writer) in a child process with
    ``SOFTLAB_WIRE_KERNEL=kernel``, the compiled pass's import and compile included."""
    code = ("import sys, time\n"
            "from softlab.device import open_device\n"
            "from softlab.protocols.record import record\n"
            "start = time.process_time()\n"
            "with open_device('sim://lvpcc-joint?clock=virtual&seed=3') as dev:\n"
            f"    record(dev, {str(folder / ('wire-' + kernel + '.h5'))!r}, {seconds!r}, 500.0,"
            " force=True)\n"
            "print(time.process_time() - start)\n")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                         text=True, env={**ENV, "SOFTLAB_WIRE_KERNEL": kernel}, check=True)
    return float(out.stdout.split()[-1])


def wire_rows(rows, folder: Path, seconds: float) -> None:
    """The compiled wire pass (``softlab.device._wire_kernel``, numba) against the numpy /
    Python path it is tested equal to: the host's decoding and the board's encoding of one
    second of the lvpcc joint's 23 channels (best of 7, alternating, CPU seconds), its
    one-time compile, and the whole recording per CPU second with the pass forced
    (``SOFTLAB_WIRE_KERNEL=numba``, its compile included) against ``numpy``, two child
    processes each, alternating (``auto`` compiles only from ``KERNEL_MIN_LINES`` lines)."""
    from softlab.device import codec
    from softlab.device.sim import board
    from softlab.device.sim.lvpcc_joint import LVPCCJoint
    from softlab.rigs import load_rig

    start = time.process_time()
    from softlab.device import _wire_kernel as kernel
    kernel.warm_up()
    compile_s = time.process_time() - start
    plant = LVPCCJoint(load_rig("lvpcc-joint"), np.random.default_rng(3))
    times = 1.0 + np.arange(500) / 500.0
    values = plant.outputs(times)
    formats = [c.fmt for c in plant.wire_channels]
    places = [int(f[2]) if f != "%d" else -1 for f in formats]
    seq, board_us = np.arange(500), np.round(times * 1e6).astype(np.int64)
    lines = board.encode_sample_lines(seq, board_us, values, formats)
    raw = b"".join(lines).split(b"\n")[:-1]
    c = len(formats)
    jobs = {"decode numpy": lambda: codec.decode_lines(raw, c, True),
            "decode compiled": lambda: codec.decode_compiled(raw, c, True, kernel),
            "encode numpy": lambda: board.encode_sample_lines(seq, board_us, values, formats),
            "encode compiled": lambda: board._encode_compiled(kernel, seq, board_us, values,
                                                               formats, places)}
    same = (board._encode_compiled(kernel, seq, board_us, values, formats, places) == lines
            and codec.decode_compiled(raw, c, True, kernel).values.tobytes()
            == codec.decode_lines(raw, c, True).values.tobytes())
    best = {}
    for _ in range(7):
        for name, job in jobs.items():
            t0 = time.process_time()
            for _ in range(4):
                job()
            best[name] = min(best.get(name, np.inf), (time.process_time() - t0) / 4)
    per = {k: 500 / v for k, v in best.items()}
    bits = "bytes equal" if same else "bytes DIFFER"
    row(rows, f"  its host's decoding, compiled wire pass (per CPU s; {bits})",
        per["decode compiled"], "lines/s", f"decode_lines {per['decode numpy']:,.0f}/s",
        per["decode compiled"] / per["decode numpy"], "", same)
    row(rows, "  its board's lines, compiled encoder (per CPU s)", per["encode compiled"],
        "lines/s", f"block encoder {per['encode numpy']:,.0f}/s",
        per["encode compiled"] / per["encode numpy"], "", same)
    row(rows, "  the compiled pass's one-time compile (numba import included, CPU)",
        compile_s, "s", "", float("nan"), "", True)
    cpu = {"numpy": [], "numba": []}
    for _ in range(2):
        for k in cpu:
            cpu[k].append(_record_child(folder, seconds, k))
    n = seconds * 500
    fast, slow = n / min(cpu["numba"]), n / min(cpu["numpy"])
    row(rows, f"  record {seconds:g} s per CPU s, SOFTLAB_WIRE_KERNEL=numba (compile included)",
        fast, "samples/s", f"numpy wire {slow:,.0f}/s", fast / slow, "", True)


def size_rows(rows, folder: Path, seconds: float) -> None:
    """The session's bytes per sample with the default filter (``store.COMPRESSION``,
    applied at close) against the uncompressed writer, on the same recording, and what the
    compression costs the whole record (its rate against the uncompressed writer's)."""
    from softlab import store

    n0, t0, b0 = _record(folder, "none", seconds, None)
    n2, t2, b2 = _record(folder, "whole", seconds, store.COMPRESSION, lines=False)
    n1, t1, b1 = _record(folder, "chosen", seconds, store.COMPRESSION)
    per, plain, whole = b1 / n1, b0 / n0, b2 / n2
    kind, level = store.COMPRESSION or ("none", None)
    lines = ", the wire's sample lines as rows" if store.WIRE_LINES else ""
    row(rows, f"  session size, that recording, {kind} {level or ''} + shuffle{lines} (at "
        "close)", per, "B/sample", f"uncompressed {plain:.0f} B", per / plain, "<= 120 B",
        per <= 120)
    row(rows, "  the same, every received byte kept whole (format version 1)", whole,
        "B/sample", f"uncompressed {plain:.0f} B", whole / plain, "<= 120 B", whole <= 120)
    row(rows, "  record with it, against the uncompressed writer", n1 / t1, "samples/s",
        f"uncompressed {n0 / t0:,.0f}/s", (n1 / t1) / (n0 / t0), "(cost of compressing)",
        True)
    row(rows, "  record, bytes kept whole, against the uncompressed writer", n2 / t2,
        "samples/s", f"uncompressed {n0 / t0:,.0f}/s", (n2 / t2) / (n0 / t0),
        "(cost of compressing)", True)


def encoder_row(rows) -> None:
    """The simulated board's block encoder against the codec's printf loop, on one block of
    the lvpcc joint's 23 channels (500 samples: one second), best of 7 each, alternating."""
    from softlab.device.codec import encode_samples
    from softlab.device.sim.board import encode_sample_lines
    from softlab.device.sim.lvpcc_joint import LVPCCJoint
    from softlab.rigs import load_rig

    plant = LVPCCJoint(load_rig("lvpcc-joint"), np.random.default_rng(3))
    times = 1.0 + np.arange(500) / 500.0
    values = plant.outputs(times)
    formats = [c.fmt for c in plant.wire_channels]
    seq, board_us = np.arange(500), np.round(times * 1e6).astype(np.int64)
    best = {}
    for _ in range(7):     # alternating: a change of the machine's load hits both
        for name, encode in (("loop", lambda: encode_samples(seq, board_us, values, formats)),
                             ("block", lambda: encode_sample_lines(seq, board_us, values,
                                                                   formats))):
            start = time.perf_counter()
            encode()
            best[name] = min(best.get(name, np.inf), time.perf_counter() - start)
    per = {k: 500 / v for k, v in best.items()}
    row(rows, "  its board's sample lines, block encoder (23 channels)", per["block"],
        "lines/s", f"codec loop {per['loop']:,.0f}/s", per["block"] / per["loop"], "", True)


def motors_row(rows) -> None:
    """The sperling arm's motors over one target move (the calibration's steps: the on-board
    P loop at 1 kHz, 500 Hz samples, 0.25 s blocks), closed-form runs against the per-step
    loop (``_motor_travel_stepwise``)."""
    from softlab.device.sim.sperling_arm import SperlingArm
    from softlab.rigs import load_rig

    rig = load_rig("sperling-arm")
    took = {}
    for _ in range(3):     # best of 3 each, alternating
        for name in ("_motor_travel", "_motor_travel_stepwise"):
            plant = SperlingArm(rig, np.random.default_rng(0), noise=0.0)
            plant.targets([120.0, 120.0, 120.0])
            start = time.perf_counter()
            for _ in range(16):    # 4 s
                getattr(plant, name)(plant.t + np.arange(1, 126) / 500.0)
            took[name] = min(took.get(name, np.inf), time.perf_counter() - start)
    rate = {k: 2000 / v for k, v in took.items()}
    row(rows, "  its motors, closed-form runs (one 4 s target move)", rate["_motor_travel"],
        "samples/s", f"per-step loop {rate['_motor_travel_stepwise']:,.0f}/s",
        rate["_motor_travel"] / rate["_motor_travel_stepwise"], "", True)



def table_row(rows) -> None:
    """The sperling arm's spline table with its basis cached for a repeated point set
    (``tables.last_call_cache`` on ``BicubicTable._basis``) against the table as the arm
    uses it: the ``ev`` calls of a 4 s target move and release (0.25 s blocks, as the
    calibration reads), captured, then replayed on both, best of 5 each, alternating; the
    results compared to the bit."""
    from softlab.device.sim import sperling_arm as sa
    from softlab.device.sim import tables
    from softlab.rigs import load_rig

    calls = []
    ev = sa.BicubicTable.ev

    def capture(self, moment, force, which):
        calls.append((np.array(moment, float).ravel(), np.array(force, float).ravel(),
                      tuple(which)))
        return ev(self, moment, force, which)

    plant = sa.SperlingArm(load_rig("sperling-arm"), np.random.default_rng(0))
    sa.BicubicTable.ev = capture        # in this process only, to capture the calls
    try:
        for target in (120.0, 0.0):
            plant.targets([target] * 3)
            for _ in range(16):     # the move, then a hold
                plant.outputs(plant.t + np.arange(1, 126) / 500.0)
    finally:
        sa.BicubicTable.ev = ev

    class Cached(sa.BicubicTable):
        _basis = tables.last_call_cache(sa.BicubicTable._basis)

    table = plant.mechanics.table
    both = {"plain": table, "cached": Cached(table.tx[None], table.ty[None], table.c)}
    repeats = sum(1 for a, b in zip(calls[:-1], calls[1:], strict=True)
                  if a[0].tobytes() == b[0].tobytes() and a[1].tobytes() == b[1].tobytes())
    out, best = {}, {}
    for _ in range(5):
        for name, t in both.items():
            start = time.perf_counter()
            out[name] = [t.ev(m, f, w) for m, f, w in calls]
            best[name] = min(best.get(name, np.inf), time.perf_counter() - start)
    same = all(a.tobytes() == b.tobytes() for a, b in zip(out["plain"], out["cached"],
                                                         strict=True))
    row(rows, f"  its spline table, basis cached ({len(calls)} calls, {repeats} repeat the "
        f"points before; bits {'equal' if same else 'DIFFER'})", len(calls) / best["cached"],
        "calls/s", f"uncached {len(calls) / best['plain']:,.0f}/s",
        best["plain"] / best["cached"], "", same)


def calibrate_row(rows, folder: Path) -> None:
    out, session = folder / "cal.h5", folder / "cal-session.h5"
    took, _ = child([*SOFTLAB, "calibrate", "-p", "sperling-cycles", "--device",
                     "sim://sperling-arm?clock=virtual&seed=1", "-o", str(out), "--session",
                     str(session), "--force", "--json"])
    with_json = subprocess.run([*SOFTLAB, "inspect", str(session), "--json"], cwd=ROOT,
                               env=ENV, capture_output=True, text=True)
    protocol_s = float("nan")
    if with_json.returncode == 0:
        summary = json.loads(with_json.stdout)
        protocol_s = float(summary.get("duration_s") or np.nan)
    ratio = protocol_s / took
    row(rows, "calibrate -p sperling-cycles, virtual clock", took, "s",
        f"protocol {protocol_s:.0f} s", ratio, ">= 150x real time", ratio >= 150)
    # The same protocol with no plant and no board: replays of the session it just wrote
    # (the same commands, samples and wire bytes), the host's side alone. With the plant and
    # the board's encoding at no cost, this is what the calibration could take at best.
    for level, what in (("&level=wire", "its host's side alone: the same protocol on a wire "
                         "replay of its session (no plant, no board; the host decodes)"),
                        ("", "  the same on a sample replay (no decoding either)")):
        again = folder / f"cal-again{level[7:]}.h5"
        took_r, _ = child([*SOFTLAB, "calibrate", "-p", "sperling-cycles", "--device",
                           f"replay://{session}?clock=virtual{level}", "-o", str(again),
                           "--session", str(folder / f"cal-again-session{level[7:]}.h5"),
                           "--force", "--json"])
        row(rows, f"  {what}", took_r, "s", f"protocol {protocol_s:.0f} s",
            protocol_s / took_r, "", True)
    motors_row(rows)
    table_row(rows)
    ev_row(rows)


def ev_row(rows) -> None:
    """The sperling arm's spline table, a batch ``ev`` (125 points: one 0.25 s block, its
    basis cached) with ``np.take`` against the fancy-indexed gather it replaced (kept here),
    best of 7, alternating, CPU seconds; the values compared to the bit."""
    from softlab.device.sim import sperling_arm as sa
    from softlab.rigs import load_rig

    plant = sa.SperlingArm(load_rig("sperling-arm"), np.random.default_rng(0))
    table = plant.mechanics.table
    rng = np.random.default_rng(1)
    moment, force = rng.uniform(0, 0.05, 125), rng.uniform(0, 20, 125)

    def before(self, x, y, which):
        (wx, wy), (lx, ly) = self._basis(x, y)
        idx = (lx * self.nky1 + ly)[:, None] + self._offsets
        terms = (self.c[list(which)][:, idx].reshape(len(which), len(x), 4, 4)
                 * wx[:, :, None] * wy[:, None, :])
        return np.cumsum(terms.reshape(len(which), len(x), 16), axis=-1)[..., -1]

    jobs = {"take": lambda: table.ev(moment, force, (0, 1)),
            "fancy": lambda: before(table, moment, force, (0, 1))}
    same = jobs["take"]().tobytes() == jobs["fancy"]().tobytes()
    best = {}
    for _ in range(7):
        for name, job in jobs.items():
            t0 = time.process_time()
            for _ in range(200):
                job()
            best[name] = min(best.get(name, np.inf), (time.process_time() - t0) / 200)
    row(rows, f"  its spline table, a block's ev by np.take (125 points; bits "
        f"{'equal' if same else 'DIFFER'})", 1 / best["take"], "calls/s",
        f"fancy indexing {1 / best['fancy']:,.0f}/s", best["fancy"] / best["take"], "", same)


#: ``--before DIR``: a tree of softlab before a change (``git archive COMMIT | tar -x -C DIR``),
#: run on the same interpreter with ``PYTHONPATH=DIR``, beside this tree, in the same run.
BEFORE: dict[str, str] = {}


def demo_row(rows, folder: Path) -> None:
    args = [*SOFTLAB, "demo", "--clock", "virtual", "--force"]
    runs = {"after": (folder, None)}
    if BEFORE:  # taking turns: before, after, before, after (the medians of two each)
        (folder / "before").mkdir(exist_ok=True)
        runs = {"before": (folder / "before", BEFORE), **runs}
    wall: dict[str, list[float]] = {k: [] for k in runs}
    cpu: dict[str, list[float]] = {k: [] for k in runs}
    for _ in range(2 if BEFORE else 1):
        for key, (cwd, env) in runs.items():
            w, c = child_cpu(args, cwd=cwd, env=env)
            wall[key].append(w)
            cpu[key].append(c)
    took, took_cpu = statistics.median(wall["after"]), statistics.median(cpu["after"])
    row(rows, "softlab demo --clock virtual", took, "s", "target 8 s", took / 8.0, "<= 8 s",
        took <= 8.0)
    row(rows, "  its CPU time (user + system)", took_cpu, "CPU s", "target 8 s",
        took_cpu / 8.0, "", True)
    # The demo's contact step (campaign, training, detections: it needs nothing the other
    # steps make) alone, in a process of its own: on any number of cores the demo takes at
    # least this long. And the libraries that step imports, alone.
    alone = folder / "contact-alone"
    alone.mkdir(exist_ok=True)
    step = ("import sys; from pathlib import Path; from rich.console import Console; "
            "from softlab.commands import DemoContext; "
            "from softlab.commands.contact import demo_step; "
            "demo_step(DemoContext(output_dir=Path(sys.argv[1]), clock='virtual', "
            "console=Console(stderr=True), files={}))")
    w, c = child_cpu([sys.executable, "-c", step, str(alone)])
    row(rows, "  its contact step alone, in a process of its own", w, "s", "target 8 s",
        w / 8.0, "", True)
    w, c = child_cpu([sys.executable, "-c", "import sklearn.ensemble, skops.io"])
    row(rows, "    the libraries it imports alone (sklearn.ensemble, skops.io)", w, "s",
        "target 8 s", w / 8.0, "", True)
    if BEFORE:
        before, before_cpu = statistics.median(wall["before"]), statistics.median(cpu["before"])
        row(rows, "  the tree before (same run, taking turns), wall", before, "s",
            f"this tree {took:.1f} s", took / before, "", True)
        row(rows, "  the tree before, CPU time", before_cpu, "CPU s",
            f"this tree {took_cpu:.1f} s", took_cpu / before_cpu, "", True)


def _interleaved(commands: dict[str, list[str] | tuple[list[str], dict]],
                 runs: int, cwd=ROOT) -> dict[str, float]:
    """Median wall seconds of each command (its arguments, or them and its environment), the
    commands taking turns (run after run), so a change in the machine's load falls on all of
    them alike; run in ``cwd`` (not the checkout where ``--before`` is given: ``python -m``
    would find the checkout's softlab there before ``PYTHONPATH``'s)."""
    times: dict[str, list[float]] = {k: [] for k in commands}
    cpu: dict[str, list[float]] = {k: [] for k in commands}
    for _ in range(runs):
        for key, command in commands.items():
            args, env = command if isinstance(command, tuple) else (command, None)
            w, c = child_cpu(args, cwd=cwd, env=env)
            times[key].append(w)
            cpu[key].append(c)
    CPU_MEDIANS.update({k: statistics.median(v) for k, v in cpu.items()})
    return {k: statistics.median(v) for k, v in times.items()}


#: The median CPU seconds (user + system) of each command of the last :func:`_interleaved`.
CPU_MEDIANS: dict[str, float] = {}


#: A plain typer app with softlab's top-level commands, their help texts and panels, and its
#: two options (no command does anything): what typer and rich take to build and draw the
#: same help, softlab's lazy group and formatter aside. Written by :func:`_plain_help_app`.
PLAIN_HELP_APP = """from typing import Annotated

import typer

COMMANDS = {commands!r}
GROUPS = {groups!r}
app = typer.Typer(name="softlab", help={help!r}, no_args_is_help=True, add_completion=False,
                  pretty_exceptions_enable=False, rich_markup_mode="rich")


@app.callback()
def _main(
    debug: Annotated[bool, typer.Option("--debug", help="Show tracebacks on errors.")] = False,
    version: Annotated[bool, typer.Option("--version", is_eager=True,
                                          help="Print the version and exit.")] = False,
) -> None:
    pass


for name, text, short, hidden, panel in COMMANDS:
    def command():
        pass
    command.__doc__ = text
    app.command(name, short_help=short, hidden=hidden, rich_help_panel=panel)(command)
for name, text, short, hidden, panel in GROUPS:
    app.add_typer(typer.Typer(help=text, short_help=short), name=name, hidden=hidden,
                  rich_help_panel=panel)
app(prog_name="softlab")
"""


def _plain_help_app(path: Path) -> Path:
    """Write :data:`PLAIN_HELP_APP` for this tree's commands (read from ``softlab.cli``'s
    registrations, in this process: not timed)."""
    import inspect

    import typer.main
    from typer.models import DefaultPlaceholder

    import softlab.cli as cli

    def value(x):
        return x.value if isinstance(x, DefaultPlaceholder) else x

    commands = [(cli._name(i), inspect.cleandoc(i.help) if i.help is not None
                 else inspect.getdoc(i.callback), value(i.short_help), bool(value(i.hidden)),
                 value(i.rich_help_panel)) for i in cli.commands.registered_commands]
    groups = []
    for info in cli.commands.registered_groups:
        g = typer.main.solve_typer_info_defaults(info)
        groups.append((cli._name(info), value(g.help), value(g.short_help),
                       bool(value(g.hidden)), value(g.rich_help_panel)))
    path.write_text(PLAIN_HELP_APP.format(commands=commands, groups=groups,
                                          help=cli.app.info.help))
    return path


def startup_rows(rows, folder: Path, runs: int = 5) -> None:
    out = folder / "short.h5"
    plain = _plain_help_app(folder / "plain_help.py")
    record = [*SOFTLAB, "record", "--device", "sim://sperling-arm", "--duration", "0.2",
              "-o", str(out), "--force"]
    before = {"help_before": ([*SOFTLAB, "--help"], BEFORE),
              "record_before": (record, BEFORE)} if BEFORE else {}
    t = _interleaved({
        **before,
        "help": [*SOFTLAB, "--help"],
        "plain_help": [sys.executable, str(plain), "--help"],
        "floor": [sys.executable, "-c", "import typer, rich"],
        # the rich modules that typer's help renders with (rich_utils' own imports aside):
        # what a help text drawn by rich costs above the floor before anything is drawn
        "rich_help": [sys.executable, "-c", "import typer, rich, rich.console, rich.table, "
                      "rich.panel, rich.columns, rich.align, rich.padding, rich.text, "
                      "rich.highlighter, rich.theme"],
        "record": record,
        "floor2": [sys.executable, "-c", "import typer, rich, numpy, h5py"],
        # typer (0.29) checks every option's value with pydantic when a command runs; softlab
        # reads its plain options without it (cli._without_pydantic): what that import costs
        "typer_run": [sys.executable, "-c", "import typer, rich, numpy, h5py, typer._adapters"],
    }, runs, cwd=folder if BEFORE else ROOT)
    row(rows, "softlab --help", t["help"], "s", f"import typer, rich {t['floor']:.3f} s",
        t["help"] / t["floor"], "<= 1.5x", t["help"] / t["floor"] <= 1.5)
    row(rows, "  its floor with rich's help modules (console, table, panel, ...)",
        t["rich_help"], "s", f"import typer, rich {t['floor']:.3f} s",
        t["rich_help"] / t["floor"], "(for scale)", True)
    row(rows, "  a plain typer app of the same commands and help texts, --help",
        t["plain_help"], "s", f"import typer, rich {t['floor']:.3f} s",
        t["plain_help"] / t["floor"], "(for scale)", True)
    beyond = t["record"] - 0.2 - SIM_BOOT_S
    row(rows, "record sim://sperling-arm 0.2 s, beyond 0.2 s + 0.5 s boot", beyond, "s",
        f"import typer, rich, numpy, h5py {t['floor2']:.3f} s", beyond / t["floor2"], "<= 2x",
        beyond / t["floor2"] <= 2.0)
    row(rows, "  typer's pydantic (typer._adapters), which softlab's commands do not import",
        t["typer_run"], "s",
        f"import typer, rich, numpy, h5py {t['floor2']:.3f} s", t["typer_run"] / t["floor2"],
        "(for scale)", True)
    c = CPU_MEDIANS
    row(rows, "  softlab --help, CPU time (user + system)", c["help"], "CPU s",
        f"import typer, rich {c['floor']:.3f} CPU s", c["help"] / c["floor"], "", True)
    row(rows, "  rich's help modules, CPU time", c["rich_help"], "CPU s",
        f"import typer, rich {c['floor']:.3f} CPU s", c["rich_help"] / c["floor"], "", True)
    row(rows, "  record ..., CPU time (no waits to take off)", c["record"], "CPU s",
        f"import typer, rich, numpy, h5py {c['floor2']:.3f} CPU s", c["record"] / c["floor2"],
        "", True)
    if BEFORE:
        row(rows, "  softlab --help, the tree before, CPU time", c["help_before"], "CPU s",
            f"import typer, rich {c['floor']:.3f} CPU s", c["help_before"] / c["floor"], "",
            True)
        row(rows, "  record ..., the tree before, CPU time", c["record_before"], "CPU s",
            f"import typer, rich, numpy, h5py {c['floor2']:.3f} CPU s",
            c["record_before"] / c["floor2"], "", True)
        row(rows, "  softlab --help, the tree before (same run)", t["help_before"], "s",
            f"import typer, rich {t['floor']:.3f} s", t["help_before"] / t["floor"], "", True)
        was = t["record_before"] - 0.2 - SIM_BOOT_S
        row(rows, "  record ..., beyond 0.2 s + 0.5 s boot, the tree before (same run)", was,
            "s", f"import typer, rich, numpy, h5py {t['floor2']:.3f} s", was / t["floor2"], "",
            True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=1_000_000)
    ap.add_argument("--record-seconds", type=float, default=200.0)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--before", type=Path, default=None, help="a softlab tree before a change "
                    "(git archive COMMIT | tar -x -C DIR): the estimate, start-up and demo "
                    "rows run it too, taking turns with this tree")
    ap.add_argument("--only", default="", help="comma-separated rows to measure: estimate, "
                    "rod, record, size, calibrate, demo, startup (default: all)")
    args = ap.parse_args(argv)
    only = {x.strip() for x in args.only.split(",") if x.strip()}

    def want(name: str) -> bool:
        return not only or name in only

    if args.before is not None:
        if not (args.before / "softlab" / "__init__.py").is_file():
            raise SystemExit(f"--before {args.before}: no softlab/ package in it")
        BEFORE["PYTHONPATH"] = str(args.before.resolve())
    if args.quick:
        args.samples, args.record_seconds = 100_000, 20.0
    load = os.getloadavg()
    rows: list = []
    with tempfile.TemporaryDirectory(prefix="bench-lab-scale-") as tmp:
        folder = Path(tmp)
        for name, measure in (("estimate", lambda: estimate_rows(rows, folder, args.samples)),
                              ("rod", lambda: rod_rows(rows)),
                              ("record", lambda: record_rows(rows, folder,
                                                             args.record_seconds)),
                              ("size", lambda: size_rows(rows, folder, args.record_seconds)),
                              ("calibrate", lambda: calibrate_row(rows, folder)),
                              ("demo", lambda: demo_row(rows, folder)),
                              ("startup", lambda: startup_rows(rows, folder))):
            if want(name):
                measure()
    print(f"{platform.node()}: {os.cpu_count()} CPUs, {platform.processor() or platform.machine()}"
          f", Python {platform.python_version()}; load average before "
          f"{', '.join(f'{x:.1f}' for x in load)}, after "
          f"{', '.join(f'{x:.1f}' for x in os.getloadavg())}\n")
    print("| what | measured | yardstick (same run) | ratio | target | met |\n"
          "|---|---|---|---|---|---|")
    for what, value, unit, yardstick, ratio, target, ok in rows:
        shown = f"{value:,.0f} {unit}" if value >= 100 else f"{value:.3g} {unit}"
        if not target:      # a figure stated beside a row, judged by no target of its own
            stated = f"{ratio:.2f}x" if ratio == ratio else ""
            print(f"| {what} | {shown} | {yardstick} | {stated} | | |")
            continue
        print(f"| {what} | {shown} | {yardstick} | {ratio:.2f}x | {target} | "
              f"{'yes' if ok else 'no'} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
