"""The output of ``softlab estimate``: a copy of the input with ``estimates/<model>/`` added.

:class:`_OutputWriter` fills the copy block by block (the estimates of every model, their
flags and parameters, each dataset with its unit) and publishes it through the store
(:class:`softlab.store.PartialOutput`: the partial file created exclusively, locked, renamed
into place when complete); :data:`PARAM_UNITS` says each estimator parameter's unit.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
from pathlib import Path

import numpy as np

import softlab
from softlab.errors import SessionFileError
from softlab.estimators import Estimate
from softlab.formats.json_values import json_safe
from softlab.store import PartialOutput, update_copy

#: Units of the estimators' parameters, by name (others are written without a unit).
PARAM_UNITS = {
    "kappa": "1/m", "phi": "rad", "ell": "m", "Pt": "m", "alpha1": "rad", "alpha2": "rad",
    "alpha": "rad", "curvature0": "1/m", "curvature1": "1/m^2", "curvature2": "1/m^3",
    "theta": "rad", "length0": "m", "length": "m", "sharpness": "rad/m^n",
    "tip_force_x_per_ei": "1/m^2", "tip_force_y_per_ei": "1/m^2", "tip_moment_per_ei": "1/m",
    "base_moment_per_ei": "1/m", "tip_force_x": "N", "tip_force_y": "N", "tip_moment": "N m",
    "residual": "rad", "smoothed": "1",
}


def _utc_now() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")


#: Bytes reserved beyond each model's datasets, for HDF5's own records (headers, attributes).
RESERVE_BYTES = 1 << 16


class _OutputWriter:
    """A copy of the input at ``output`` with ``estimates/<model>/`` groups, filled block by
    block; written to the output's partial file through the store (:class:`PartialOutput`:
    created exclusively, locked, each model's room reserved before HDF5 writes it, renamed
    into place by :meth:`close`)."""

    def __init__(self, input_path: Path, output: Path, calibration, force: bool):
        self.input_path, self.output, self.calibration = input_path, output, calibration
        self._out = PartialOutput(output, force, inputs=[input_path, calibration])
        self.tmp = self._out.path
        try:
            self.file = update_copy(self._out, input_path)
        except BaseException:
            self._out.abort()
            raise
        group = self.file.require_group("estimates")
        group.attrs["description"] = ("shape estimates per model (softlab estimate; "
                                      "docs/estimate.md)")
        self.group = group

    def _dataset(self, parent, name, n, row_shape, dtype, unit, description):
        rows = max(1, min(n, 16384))
        ds = parent.create_dataset(name, shape=(n,) + row_shape, dtype=dtype,
                                   chunks=(rows,) + row_shape)
        ds.attrs["units"] = unit
        ds.attrs["description"] = description
        return ds

    def put(self, model: str, lo: int, hi: int, est: Estimate, n: int) -> None:
        if lo == 0:
            # Every value of this model's datasets (tip, points, flags, params), 8 bytes each:
            # a full disk is one line now, not a failed HDF5 write half-way through.
            values = 3 + (int(np.prod(est.points.shape[1:])) if est.points is not None else 0) \
                + 1 + len(est.params)
            self._out.reserve(8 * n * values + RESERVE_BYTES)
            if model in self.group:
                del self.group[model]
            g = self.group.create_group(model)
            self._dataset(g, "tip", n, (3,), "f8", "m", "estimated tip position (x, y, z)")
            if est.points is not None:
                self._dataset(g, "points", n, est.points.shape[1:], "f8", "m",
                              "estimated positions of the tracked points, (sample, point, "
                              "xyz); see point_names")
            self._dataset(g, "flags", n, (), "i8", "1", "bitmask per sample; see flag_names")
            params = g.create_group("params")
            for name in est.params:
                self._dataset(params, name, n, (), "f8", PARAM_UNITS.get(name, ""),
                              f"model parameter {name}")
        g = self.group[model]
        g["tip"][lo:hi] = est.tip
        if est.points is not None and "points" in g:
            g["points"][lo:hi] = est.points
        g["flags"][lo:hi] = np.zeros(hi - lo, np.int64) if est.flags is None else est.flags
        for name, values in est.params.items():
            g["params"][name][lo:hi] = values

    def finish(self, model: str, est: Estimate, metrics_json: dict) -> None:
        a = self.group[model].attrs
        a["model"] = model
        a["source"] = getattr(est, "source", "") or ""
        a["created_utc"] = _utc_now()
        a["softlab_version"] = softlab.__version__
        a["input"] = str(self.input_path)
        a["calibration"] = str(self.calibration) if self.calibration is not None else ""
        a["point_names"] = json.dumps(list(est.point_names))
        a["flag_names"] = json.dumps({str(k): v for k, v in est.flag_names.items()})
        a["metrics"] = json.dumps(json_safe(metrics_json))

    def close(self) -> None:
        try:
            self.file.close()
        except (OSError, RuntimeError) as exc:
            self.abort()
            raise SessionFileError(f"cannot write '{self.output}': {exc}") from None
        self._out.trim_hdf5()
        self._out.commit()

    def abort(self) -> None:
        with contextlib.suppress(Exception):
            self.file.close()
        self._out.abort()


__all__ = ["PARAM_UNITS"]
