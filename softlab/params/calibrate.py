"""The calibration protocols' parameters (``softlab calibrate -p NAME``'s options): one table per
protocol family (Sperling 2018's cycles and working space, Maselli et al.'s tensile curves and
I-Support patterns), in a protocol file's ``[parameters]``; :data:`PROTOCOL_TABLES` names the
table of every calibration protocol, :func:`options` the command's one option per name.
"""

from __future__ import annotations

from softlab.params import STREAM_RATE, Param, value_words

#: Counts are bounded so that no protocol file can ask for an absurd plan (memory, hours).
MAX_CYCLES = 1000


MAX_STEPS = 10_000


RATE = STREAM_RATE


def _pos(default, unit: str, doc: str, max: float | None = None) -> Param:
    return Param(float, default, unit=unit, doc=doc, min=0, min_open=True, max=max)


def _nonneg(default, unit: str, doc: str, max: float | None = None) -> Param:
    return Param(float, default, unit=unit, doc=doc, min=0, max=max)


SPERLING_PARAMS: dict[str, Param] = {
    "cycles": Param(int, 5, unit="1", doc="N_cycles: sweeps down and up", min=2,
                    max=MAX_CYCLES),
    "steps": Param(int, 10, unit="1", doc="N_steps: steps from c_max to 0", min=1,
                   max=MAX_STEPS),
    "c_max_counts": _pos(120.0, "count", "the counter all motors start each cycle from",
                         max=1e7),
    "settle_s": _nonneg(3.0, "s", "wait after each step before reading", max=3600),
    "read_s": _pos(1.0, "s", "reading window at each step (averaged)", max=3600),
    "rate_hz": RATE,
    "discard_cycles": Param(int, 1, unit="1", doc="leading cycles left out of the fit "
                            "(Mullins effect)", min=0, max=MAX_CYCLES),
    "degree": Param(int, 3, unit="1", doc="polynomial degree of length(resistance)", min=1,
                    max=9),
    "monotonic_tolerance_m": _nonneg(1e-4, "m", "largest backward run of a fit tolerated",
                                     max=1),
    "min_span_m": _nonneg(1e-3, "m", "a sensor whose reference length spans less never moved",
                          max=1),
    "release_at_end": Param(bool, True, doc="move every motor back to 0 at the end"),
    "sensors": Param("strings", [], doc="sensor channels (default: every resistance channel)",
                     max_items=64),
    "reference": Param("table", {}, doc="{sensor: truth channel} (default: length truth by "
                       "order)"),
}


#: sperling-workspace (workspace_plan, below): each tendon alone, then in pairs.
WORKSPACE_PARAMS: dict[str, Param] = {
    **SPERLING_PARAMS,
    "cycles": Param(int, 2, unit="1", doc="passes over every group (the first is discarded)",
                    min=2, max=MAX_CYCLES),
    "steps": Param(int, 6, unit="1", doc="steps from 0 up to c_max (and back)", min=1,
                   max=MAX_STEPS),
    "c_max_counts": _pos(170.0, "count", "the counter a group's tendons are pulled to",
                         max=1e7),
    "groups": Param("strings", ["1", "2", "3", "1+2", "2+3", "1+3"],
                    doc="tendons stepped together, one group at a time (1, 2+3, ...)",
                    min_items=1, max_items=64),
    "slack_length_m": _nonneg(0.0, "m", "reads of a sensor shorter than this are slack and "
                              "left out (0: the rig's sensor_rest_length_m + 0.5 mm)", max=10),
}


MM_PER_MIN = 1.0 / 60000.0  # m/s


TENSILE_PARAMS: dict[str, Param] = {
    "speeds_m_per_s": Param("floats", [200 * MM_PER_MIN, 300 * MM_PER_MIN, 400 * MM_PER_MIN,
                                       500 * MM_PER_MIN], unit="m/s", doc="crosshead speeds",
                            min=0, min_open=True, max=1.0, min_items=1, max_items=100),
    "cycles": Param(int, 5, unit="1", doc="cycles per speed", min=2, max=MAX_CYCLES),
    "max_strain_ratio": Param(float, 0.5, unit="1", doc="peak strain of each cycle", min=0,
                              min_open=True, max=1.0),
    "discard_cycles": Param(int, 1, unit="1", doc="leading cycles of each speed left out",
                            min=0, max=MAX_CYCLES),
    "rest_s": _pos(2.0, "s", "rest before the first cycle (R0)", max=3600),
    "rate_hz": RATE,
    "filter_numtaps": Param(int, 11, unit="1", doc="FIR taps (fir1 order 10; 1: no filter)",
                            min=1, max=1001),
    "filter_cutoff_ratio": Param(float, 0.1, unit="1", doc="normalized cut-off (1 = Nyquist)",
                                 min=0, max=1, min_open=True, max_open=True),
    "load_degree": Param(int, 4, unit="1", doc="degree of the load curve", min=1, max=9),
    "unload_degree": Param(int, 0, unit="1", doc="degree of the unload curve; 0: the lowest "
                           "of 1..4 whose R² reaches unload_min_r2 (Table I's linear where the "
                           "data are)", min=0, max=9),
    "unload_min_r2": Param(float, 0.99, unit="1", doc="auto unload degree: the R² to reach",
                           min=0, min_open=True, max=1),
    "grid_points_count": Param(int, 101, unit="1", doc="strain grid of the averaged curves",
                               min=10, max=100_000),
    "min_slope_ratio": _nonneg(0.05, "1", "|d(R/R0)/d(strain)| below this counts as flat"),
    "dead_band_ratio": _nonneg(0.005, "1", "change of R/R0 that counts as a reversal"),
    "monotonic_tolerance_ratio": _nonneg(0.002, "1", "largest backward run (strain) "
                                         "tolerated"),
    "length_source": Param(str, "crosshead", doc="the channel giving the specimens' "
                           "extension"),
    "sensors": Param("strings", [], doc="specimen channels (default: every resistance "
                     "channel)", max_items=64),
    "reference": Param("table", {}, doc="{sensor: truth channel} (default: the length truth)"),
}


ISUPPORT_PARAMS: dict[str, Param] = {
    "max_pressure_pa": _pos(400000.0, "Pa", "100 % pressure of the patterns", max=1e7),
    "levels_ratio": Param("floats", [0.5, 1.0, 0.5], unit="1", doc="pattern steps, fractions "
                          "of the maximum", min=0, max=1, min_items=1, max_items=1000),
    "holds_s": Param("floats", [2.0, 4.0, 2.0], unit="s", doc="how long each step is held",
                     min=0, max=3600, min_items=1, max_items=1000),
    "rest_s": _nonneg(2.0, "s", "rest at 0 after each activation", max=3600),
    "repeats": Param(int, 3, unit="1", doc="repetitions of the pattern", min=1,
                     max=MAX_CYCLES),
    "duration_s": _pos(1200.0, "s", "babbling: length of the random activation", max=86400),
    "command_rate_hz": _pos(10.0, "Hz", "babbling: command updates per second", max=1000),
    "command_seed": Param(int, 0, unit="1", doc="babbling: seed of the random commands",
                          min=0, max=2**63 - 1),
    "tare_s": _pos(3.0, "s", "rest at the start, giving each strip's R0", max=3600),
    "rate_hz": RATE,
    "material": Param(str, "", doc="material curves: a tensile calibration file (required), "
                      "or 'rig' for Table I"),
    "dead_band_ratio": _nonneg(0.005, "1", "change of R/R0 that counts as a reversal"),
    "slack_band_ratio": _nonneg(0.01, "1", "plain strips within this of R0 read as slack"),
    "filter_numtaps": Param(int, 11, unit="1", doc="FIR taps of the prefilter (1: none)",
                            min=1, max=1001),
    "filter_cutoff_ratio": Param(float, 0.1, unit="1", doc="normalized cut-off of the "
                                 "prefilter", min=0, max=1, min_open=True, max_open=True),
}


#: The I-Support estimates' low-pass, Hz (the paper's step 3; softlab.numerics.isupport's
#: OUTPUT_FILTER_HZ, which a test checks).
OUTPUT_FILTER_HZ = 0.5

#: The generalization test (``softlab generalize``): which pattern calibrates, which are
#: tested, the output filter; its [overrides.PATTERN] tables are the protocol's own.
GENERALIZATION: dict[str, Param] = {
    "calibrate_on": Param(str, doc="the pattern that calibrates (isupport-pattern1, ...)"),
    "test_on": Param("strings", doc="the patterns recorded and scored", min_items=1,
                     max_items=100),
    "output_filter_hz": Param(float, OUTPUT_FILTER_HZ, unit="Hz", doc="low-pass of the "
                              "estimates (step 3 of the paper's pipeline; 0: none)", min=0,
                              max=1000),
}

#: Every calibration protocol's parameter table, by the protocol's name.
PROTOCOL_TABLES: dict[str, dict[str, Param]] = {
    "sperling-cycles": SPERLING_PARAMS,
    "sperling-workspace": WORKSPACE_PARAMS,
    "electrolycra-load-unload": TENSILE_PARAMS,
    "isupport-pattern1": ISUPPORT_PARAMS,
    "isupport-pattern2": ISUPPORT_PARAMS,
    "isupport-babbling": ISUPPORT_PARAMS,
}


def options() -> tuple[dict[str, Param], dict[str, str]]:
    """The calibrate command's options: one per parameter name of any calibration protocol
    (its Param in the first protocol that has it), and each option's help: the meaning, the
    unit, the protocols it applies to and each one's default. The protocol chosen (-p) reads
    and checks the value by its own Param, as it does ``--set``'s."""
    table: dict[str, Param] = {}
    where: dict[str, list[str]] = {}
    for name, params in PROTOCOL_TABLES.items():
        for key, param in params.items():
            table.setdefault(key, param)
            where.setdefault(key, []).append(name)
    helps = {}
    for key, param in table.items():
        doc = param.doc[:1].upper() + param.doc[1:]
        unit = f"; unit {param.unit}" if param.unit else ""
        defaults = {PROTOCOL_TABLES[n][key].default for n in where[key]
                    if not isinstance(PROTOCOL_TABLES[n][key].default, list | dict)}
        if len(where[key]) == len(PROTOCOL_TABLES):
            used = "every protocol"
        else:
            used = ", ".join(dict.fromkeys(where[key]))
        default = (f"default {value_words(param.default)}" if len(defaults) <= 1 else "default: "
                   + ", ".join(f"{n} {value_words(PROTOCOL_TABLES[n][key].default)}"
                               for n in where[key]))
        helps[key] = f"{doc}{unit}; {used}; {default}."
    return table, helps
