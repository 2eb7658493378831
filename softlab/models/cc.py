"""Constant-curvature (CC) kinematics of one continuum section.

After Webster & Jones (2010), "Design and kinematic modeling of constant curvature continuum
robots: a review", written out again here because the thesis transcription of it (Sperling 2018,
ch. 4 and Appendix A) carries sign errors (see "Notes on the sources" below).

Convention
----------
* Right-handed frame, base at the origin, ``z`` along the undeformed backbone.
* Configuration ``(kappa, phi, ell)``:

  - ``kappa`` (1/m) >= 0: curvature of the backbone;
  - ``phi`` (rad): direction of bending in the base xy-plane, measured from +x toward +y;
  - ``ell`` (m): arc length of the backbone.

  ``theta = kappa * ell`` (rad) is the bending angle.
* The arm bends **toward** ``phi``: the tip is at::

      ((1 - cos theta) / kappa * cos phi, (1 - cos theta) / kappa * sin phi, sin theta / kappa)

  and its frame is the base frame rotated by ``theta`` about the axis
  ``(-sin phi, cos phi, 0)`` (perpendicular to the bending plane), so the tip tangent is
  ``(sin theta cos phi, sin theta sin phi, cos theta)``.
* A length sensor or tendon at angle ``a`` (rad, from +x toward +y) and distance ``r`` (m) from
  the centre line has length ``ell * (1 - kappa * r * cos(a - phi))``: it shortens on the side
  toward which the arm bends.

No function divides by ``kappa``: the closed forms are rewritten with
``sinc(x) = sin(x) / x`` (``(1 - cos theta) / kappa = ell * sin(theta/2) * sinc(theta/2)``,
``sin(theta) / kappa = ell * cos(theta/2) * sinc(theta/2)``), which are exact for every bending
angle (beyond 90 and beyond 180 degrees included) and finite and smooth as ``kappa -> 0``.
A negative ``kappa`` is accepted by the forward functions and means bending toward ``phi + pi``;
the inverse functions always return ``kappa >= 0``.

All functions broadcast over leading sample axes ``...`` and use SI units (m, rad).

Notes on the sources
--------------------
* Thesis eqs (4.2)-(4.4): ``T_phi`` is a rotation by ``-phi`` and the rotation block of
  ``T_{r,theta}`` is transposed, so eq (4.6) gives ``y = sin phi (cos kl - 1)/k``, i.e. the arm
  would bend toward ``-phi`` while the tendon model (4.14) shortens the tendon at ``+phi``. Here
  both agree: the arm bends toward ``+phi``. The product ``T_phi T_bend`` also lacks the
  trailing ``R_z(-phi)``, which adds a spurious twist to the tip frame; :func:`frame` uses the
  rotation about the bending axis instead.
* Thesis eq (4.10) ``ell = arcsin(z kappa) / kappa`` only holds below 90 degrees of bending;
  :func:`config_from_tip` uses ``theta = 2 atan2(rho, z)``, valid up to (not including) 360.
* Appendix A (A.4): the gradient of the length plane points *away* from the bending direction
  (sensors lengthen on the convex side). :func:`config_from_lengths` solves the same plane fit
  as a least-squares problem for any ``N >= 3`` sensors.
* Thesis eqs (4.11)-(4.13) (tendons at 90, 210, 330 degrees) agree with this convention and with
  :func:`config_from_lengths`.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "config_from_lengths",
    "lengths_from_config",
    "tip",
    "backbone",
    "frame",
    "config_from_tip",
    "length_fit_matrix",
]

# Largest condition number of the sensor design matrix accepted by config_from_lengths.
_MAX_CONDITION = 1e10


def _cos_sin(x):
    """(cos x, sin x) from t = tan(x / 2) (numpy's SIMD tan is ~7x faster than sin and cos).

    cos x = (1 - t^2) / (1 + t^2) and sin x = 2 t / (1 + t^2) are accurate to a few ulp for
    every finite x (|t| stays below ~1e17, so t^2 cannot overflow).
    """
    t = np.tan(0.5 * x)
    t2 = t * t
    inv = 1.0 / (1.0 + t2)
    return (1.0 - t2) * inv, 2.0 * t * inv


def _sinc(x, sin_x):
    """sin(x) / x given sin(x), equal to 1 at x = 0, without a division by zero."""
    out = np.ones_like(x)
    np.divide(sin_x, x, out=out, where=x != 0)
    return out


def _sensor_geometry(radius, angles):
    """Validate sensor geometry; return (radius (N,), angles (N,)) as float arrays."""
    angles = np.asarray(angles, dtype=float)
    if angles.ndim != 1:
        raise ValueError(f"angles must have shape (N,), got shape {angles.shape}")
    radius = np.asarray(radius, dtype=float)
    if radius.ndim > 1 or (radius.ndim == 1 and radius.shape != angles.shape):
        raise ValueError(
            f"radius must be a float or have the shape of angles {angles.shape}, "
            f"got shape {radius.shape}"
        )
    return np.broadcast_to(radius, angles.shape), angles


def length_fit_matrix(radius, angles):
    """Pseudo-inverse that maps N sensor lengths to ``(ell, u, v)``.

    The CC length model ``l_i = ell - u * r_i cos a_i - v * r_i sin a_i`` with
    ``u = ell kappa cos phi`` and ``v = ell kappa sin phi`` is linear in ``(ell, u, v)``;
    this returns its least-squares solution operator.

    Parameters
    ----------
    radius : float or ndarray, shape (N,), metres
        Sensor distance from the centre line.
    angles : ndarray, shape (N,), rad
        Sensor positions around the centre line, from +x toward +y. Need not be evenly spaced.

    Returns
    -------
    ndarray, shape (3, N)
        ``(ell, u, v) = P @ lengths`` (ell in m, u and v in rad).

    Raises
    ------
    ValueError
        If N < 3 or the sensor positions ``(r cos a, r sin a)`` are (nearly) collinear, so the
        bending cannot be resolved.
    """
    radius, angles = _sensor_geometry(radius, angles)
    n = angles.shape[0]
    if n < 3:
        raise ValueError(f"constant-curvature fit needs at least 3 sensors, got {n}")
    design = np.column_stack([np.ones(n), -radius * np.cos(angles), -radius * np.sin(angles)])
    singular_values = np.linalg.svd(design, compute_uv=False)
    if singular_values[-1] <= singular_values[0] / _MAX_CONDITION:
        raise ValueError(
            "sensor geometry is degenerate: the sensor positions (r cos a, r sin a) are "
            f"collinear or coincide (angles {np.round(np.degrees(angles), 3).tolist()} deg, "
            f"radius {radius.tolist()} m)"
        )
    return np.linalg.pinv(design)


def config_from_lengths(lengths, radius, angles):
    """Constant-curvature configuration from N >= 3 sensor lengths.

    Linear least squares on ``l_i = ell - u r_i cos a_i - v r_i sin a_i`` (one matrix product
    for all samples), then ``kappa = hypot(u, v) / ell`` and ``phi = atan2(v, u)``.

    Parameters
    ----------
    lengths : ndarray, shape (..., N), metres
        Sensor (or tendon) lengths along the backbone.
    radius : float or ndarray, shape (N,), metres
        Sensor distance from the centre line.
    angles : ndarray, shape (N,), rad
        Sensor positions around the centre line, from +x toward +y; arbitrary spacing.

    Returns
    -------
    kappa : ndarray, shape (...), 1/m
        Curvature, >= 0 for any physical input (``inf`` if the fitted ``ell`` is 0 while bent,
        negative only if the fitted ``ell`` is negative, i.e. for nonsensical lengths).
    phi : ndarray, shape (...), rad
        Bending direction in (-pi, pi]; exactly 0 where ``kappa == 0``.
    ell : ndarray, shape (...), metres
        Backbone arc length (the fitted length at the centre line).

    Raises
    ------
    ValueError
        If N < 3, the sensor geometry is degenerate, or ``lengths`` has the wrong last axis.
    """
    lengths = np.asarray(lengths, dtype=float)
    pinv = length_fit_matrix(radius, angles)
    if lengths.ndim < 1 or lengths.shape[-1] != pinv.shape[1]:
        raise ValueError(
            f"lengths must have shape (..., {pinv.shape[1]}) to match angles, "
            f"got shape {lengths.shape}"
        )
    # Rows 1 and 2 of pinv annihilate constant vectors, so apply them to the differences to the
    # first sensor: exactly zero for a straight arm, whatever the rounding of pinv.
    # (The differences are formed one sensor at a time into a sensor-major buffer: a loop over
    # the N sensors, far faster than a broadcast over a short last axis.)
    ell = lengths @ pinv[0]
    sample_shape = lengths.shape[:-1]
    relative = np.empty((lengths.shape[-1] - 1,) + sample_shape)
    for j in range(1, lengths.shape[-1]):
        np.subtract(lengths[..., j], lengths[..., 0], out=relative[j - 1, ...])
    u, v = (pinv[1:, 1:] @ relative.reshape(relative.shape[0], -1)).reshape((2,) + sample_shape)
    bend = np.sqrt(u * u + v * v)  # u, v are angles (rad): cannot overflow; hypot is 6x slower
    kappa = np.zeros_like(bend)
    with np.errstate(divide="ignore"):
        np.divide(bend, ell, out=kappa, where=bend != 0)
    # u + 0.0 turns -0.0 into +0.0, so a straight arm gets atan2(+-0, +0) = +-0, never +-pi.
    phi = np.arctan2(v, u + 0.0)
    return kappa, phi, ell


def lengths_from_config(kappa, phi, ell, radius, angles):
    """Sensor (or tendon) lengths of a constant-curvature configuration.

    ``l_i = ell * (1 - kappa * r_i * cos(a_i - phi))``.

    Parameters
    ----------
    kappa : ndarray, shape (...), 1/m
        Curvature.
    phi : ndarray, shape (...), rad
        Bending direction, from +x toward +y.
    ell : ndarray, shape (...), metres
        Backbone arc length.
    radius : float or ndarray, shape (N,), metres
        Sensor distance from the centre line.
    angles : ndarray, shape (N,), rad
        Sensor positions around the centre line.

    Returns
    -------
    ndarray, shape (..., N), metres
        Sensor lengths.
    """
    radius, angles = _sensor_geometry(radius, angles)
    kappa, phi, ell = (np.asarray(a, dtype=float) for a in (kappa, phi, ell))
    cos_phi, sin_phi = _cos_sin(phi)
    # cos(a - phi) = cos a cos phi + sin a sin phi: trigonometry per sample, not per sensor.
    u = (ell * kappa * cos_phi)[..., None]
    v = (ell * kappa * sin_phi)[..., None]
    return ell[..., None] - u * (radius * np.cos(angles)) - v * (radius * np.sin(angles))


def _arc_in_plane(kappa, ell):
    """In-plane tip offsets of an arc: (radial, axial) = ((1-cos t)/k, sin t/k), t = k ell."""
    half = 0.5 * kappa * ell
    cos_half, sin_half = _cos_sin(half)
    sinc_half = _sinc(half, sin_half)
    return ell * sin_half * sinc_half, ell * cos_half * sinc_half


def tip(kappa, phi, ell):
    """Tip position of a constant-curvature section.

    Parameters
    ----------
    kappa : ndarray, shape (...), 1/m
        Curvature (any value; finite and smooth through 0, any bending angle).
    phi : ndarray, shape (...), rad
        Bending direction, from +x toward +y.
    ell : ndarray, shape (...), metres
        Backbone arc length.

    Returns
    -------
    ndarray, shape (..., 3), metres
        ``(x, y, z)`` of the tip in the base frame.
    """
    kappa, phi, ell = np.broadcast_arrays(*(np.asarray(a, dtype=float) for a in (kappa, phi, ell)))
    radial, axial = _arc_in_plane(kappa, ell)
    cos_phi, sin_phi = _cos_sin(phi)
    out = np.empty(kappa.shape + (3,))
    out[..., 0] = radial * cos_phi
    out[..., 1] = radial * sin_phi
    out[..., 2] = axial
    return out


def backbone(kappa, phi, ell, fractions):
    """Points along the backbone of a constant-curvature section.

    Parameters
    ----------
    kappa : ndarray, shape (...), 1/m
        Curvature.
    phi : ndarray, shape (...), rad
        Bending direction, from +x toward +y.
    ell : ndarray, shape (...), metres
        Backbone arc length.
    fractions : ndarray, shape (F,), 1
        Arc-length fractions ``s / ell`` of the wanted points, normally in [0, 1].

    Returns
    -------
    ndarray, shape (..., F, 3), metres
        ``(x, y, z)`` of each point in the base frame.
    """
    fractions = np.asarray(fractions, dtype=float)
    if fractions.ndim != 1:
        raise ValueError(f"fractions must have shape (F,), got shape {fractions.shape}")
    kappa, phi, ell = np.broadcast_arrays(*(np.asarray(a, dtype=float) for a in (kappa, phi, ell)))
    return tip(kappa[..., None], phi[..., None], ell[..., None] * fractions)


def frame(kappa, phi, ell):
    """Homogeneous transform of the tip frame of a constant-curvature section.

    The rotation is by ``theta = kappa * ell`` about the axis ``(-sin phi, cos phi, 0)``
    perpendicular to the bending plane (no twist about the backbone), so column 2 is the tip
    tangent. This is what an IMU rigidly fixed at the tip (aligned with the base when straight)
    would report as its orientation relative to the base.

    Parameters
    ----------
    kappa : ndarray, shape (...), 1/m
        Curvature.
    phi : ndarray, shape (...), rad
        Bending direction, from +x toward +y.
    ell : ndarray, shape (...), metres
        Backbone arc length.

    Returns
    -------
    ndarray, shape (..., 4, 4)
        ``[[R, p], [0, 1]]`` with ``R`` the tip orientation and ``p`` (m) the tip position.
    """
    kappa, phi, ell = np.broadcast_arrays(*(np.asarray(a, dtype=float) for a in (kappa, phi, ell)))
    # cos, sin and versine 1 - cos (accurate at small angles) of the bending angle
    t = np.tan(0.5 * kappa * ell)
    inv = 1.0 / (1.0 + t * t)
    c_b, s_b, v_b = (1.0 - t * t) * inv, 2.0 * t * inv, 2.0 * t * t * inv
    c_p, s_p = _cos_sin(phi)
    out = np.zeros(kappa.shape + (4, 4))
    out[..., 0, 0] = c_b + v_b * s_p * s_p
    out[..., 0, 1] = -v_b * s_p * c_p
    out[..., 0, 2] = s_b * c_p
    out[..., 1, 0] = -v_b * s_p * c_p
    out[..., 1, 1] = c_b + v_b * c_p * c_p
    out[..., 1, 2] = s_b * s_p
    out[..., 2, 0] = -s_b * c_p
    out[..., 2, 1] = -s_b * s_p
    out[..., 2, 2] = c_b
    out[..., :3, 3] = tip(kappa, phi, ell)
    out[..., 3, 3] = 1.0
    return out


def config_from_tip(xyz):
    """Constant-curvature configuration that puts the tip at a given point.

    ``theta = 2 atan2(rho, z)`` with ``rho = hypot(x, y)``, ``kappa = 2 rho / (rho^2 + z^2)``,
    ``phi = atan2(y, x)`` and ``ell = theta / kappa``, the last computed as
    ``ell = d * beta / sin(beta)`` with ``d = hypot(rho, z)``, ``beta = theta / 2`` and
    ``sin(beta) = rho / d`` (no division by ``kappa``, exact as ``rho -> 0``).

    Valid for bending angles ``theta`` in [0, 2 pi): every point off the non-positive z axis has
    exactly one such arc. Limits: on the positive z axis the arm is straight (``kappa = 0``,
    ``phi = 0``, ``ell = z``); the origin gives ``(0, 0, 0)``; a point on the negative z axis
    (``theta = 2 pi``, unreachable) gives ``ell = inf`` and ``kappa = 0``. Close to the negative
    z axis (theta near 360 degrees) the inverse is ill-conditioned: ``ell`` grows like
    ``d * pi / sin(beta)``.

    Parameters
    ----------
    xyz : ndarray, shape (..., 3), metres
        Tip position in the base frame.

    Returns
    -------
    kappa : ndarray, shape (...), 1/m
        Curvature, >= 0.
    phi : ndarray, shape (...), rad
        Bending direction in (-pi, pi]; 0 on the z axis.
    ell : ndarray, shape (...), metres
        Backbone arc length.
    """
    xyz = np.asarray(xyz, dtype=float)
    if xyz.ndim < 1 or xyz.shape[-1] != 3:
        raise ValueError(f"xyz must have shape (..., 3), got shape {xyz.shape}")
    x, y, z = xyz[..., 0], xyz[..., 1], xyz[..., 2]
    rho = np.hypot(x, y)
    dist = np.hypot(rho, z)
    beta = np.arctan2(rho, z)  # half the bending angle, in [0, pi]
    on_axis = rho == 0
    # beta / sin(beta), with sin(beta) = rho / dist; its limit on the axis is 1 (z > 0) or
    # inf (z < 0, theta = 2 pi).
    ratio = np.where(z >= 0, 1.0, np.inf)
    np.divide(beta * dist, rho, out=ratio, where=~on_axis)
    ell = np.where(dist == 0, 0.0, dist * ratio)
    kappa = np.zeros_like(rho)
    np.divide(2.0 * (rho / np.where(dist == 0, 1.0, dist)), dist, out=kappa, where=~on_axis)
    phi = np.where(on_axis, 0.0, np.arctan2(y, x))
    return kappa, phi, ell
