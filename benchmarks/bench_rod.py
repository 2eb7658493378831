"""The plants' rod core (softlab/device/sim/rod.py): solves per second, cold and warm, against
``scipy.integrate.solve_bvp`` on the same problem, and the twins built on it against their
streaming rates.

Run: ``python benchmarks/bench_rod.py`` (``make bench``).

Problem: the sperling arm's rod (200 mm, Ecoflex EI, extensible, hanging under its weight) bent
by one straight tendon at 16 mm, with a tip force across it (a 3-D load): 13 states (position,
quaternion, internal force and moment) shot from the base on the default 40-step grid.

* cold: from the straight-rod guess; warm: from the previous step's solution (tension +1 %);
* batch: many load cases in one vectorized call (the plants' tables and ramps);
* solve_bvp: the same equations (rotation as a matrix, 18 states) by collocation, tol 1e-6,
  cold from the straight rod and warm from the previous solution's mesh.

Accuracy is the tests' business (tests/test_sim_rod.py); the tip of each is printed here.
"""

from __future__ import annotations

import time

import numpy as np
from scipy.integrate import solve_bvp

from softlab.device.sim import rod
from softlab.rigs import load_rig

L, E, RADIUS = 0.2, 150e3, 0.02
EI = E * np.pi * RADIUS**4 / 4
EA = E * np.pi * RADIUS**2
MASS = 1.345
R_T = 0.016
BEAM = rod.Rod(L, EI, axial_stiffness_n=EA, mass_per_length_kg_per_m=MASS)
TENDON = rod.Tendons(np.array([[R_T, 0.0]]))
G = np.array([0.0, 0.0, 9.81])
TIP_F = np.array([0.0, 0.3, 0.0])


def core(tension, guess=None):
    return rod.solve(BEAM, tendons=TENDON, tensions_n=[tension], tip_force_n=TIP_F,
                     gravity_m_per_s2=G, guess=guess)


def _hat(u):
    z = np.zeros_like(u[0])
    return np.array([[z, -u[2], u[1]], [u[2], z, -u[0]], [-u[1], u[0], z]])


def bvp(tension, guess=None):
    """solve_bvp on the composite equations with R as 9 states."""
    f = MASS * G
    r = np.array([R_T, 0.0, 0.0])

    def rhs(s, y):
        rot = y[3:12].reshape(3, 3, -1)
        n, m = y[12:15], y[15:18]
        mb = np.einsum("jin,jn->in", rot, m)
        nb = np.einsum("jin,jn->in", rot, n)
        mt = tension * np.cross(r, [0, 0, 1.0])
        u = (mb - mt[:, None]) / np.array([EI, EI, EI / 1.3])[:, None]
        v3 = 1.0 + (nb[2] - tension) / EA
        dp = rot[:, 2] * v3
        drot = np.einsum("ijn,jkn->ikn", rot, _hat(u)).reshape(9, -1)
        dn = -np.broadcast_to(f[:, None], n.shape)
        dm = -np.cross(dp.T, n.T).T
        return np.vstack([dp, drot, dn, dm])

    def bc(a, b):
        return np.concatenate([a[0:3], a[3:12] - np.eye(3).ravel(), b[12:15] - TIP_F,
                               b[15:18]])

    if guess is None:
        mesh = np.linspace(0, L, 21)
        y = np.zeros((18, mesh.size))
        y[2] = mesh
        y[3:12] = np.eye(3).ravel()[:, None]
        y[12:15] = (TIP_F + f * L)[:, None]
        sol = solve_bvp(rhs, bc, mesh, y, tol=1e-6, max_nodes=20000)
    else:
        sol = solve_bvp(rhs, bc, guess.x, guess.y, tol=1e-6, max_nodes=20000)
    return sol


def rate(fn, seconds=1.5):
    count, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        fn()
        count += 1
    return count / (time.perf_counter() - start)


def main() -> None:
    tension = 4.0
    shape = core(tension)
    sol = bvp(tension)
    print(f"tip, core:      {np.round(shape.tip * 1e3, 3)} mm ({shape.iterations} Newton)")
    print(f"tip, solve_bvp: {np.round(sol.sol(L)[:3] * 1e3, 3)} mm ({sol.status=}, "
          f"{sol.x.size} nodes)\n")
    state = {"shape": shape, "sol": sol, "t": tension}

    def core_warm():
        state["t"] *= 1.001
        state["shape"] = core(state["t"], guess=state["shape"])

    def bvp_warm():
        state["t"] *= 1.001
        state["sol"] = bvp(state["t"], guess=state["sol"])

    rows = [("core, cold", rate(lambda: core(tension))),
            ("core, warm (previous step)", rate(core_warm)),
            ("solve_bvp, cold", rate(lambda: bvp(tension))),
            ("solve_bvp, warm (previous mesh)", rate(bvp_warm))]
    tensions = np.linspace(0.5, 8.0, 1000)[:, None]
    start = time.perf_counter()
    rod.solve(BEAM, tendons=TENDON, tensions_n=tensions, tip_force_n=TIP_F, gravity_m_per_s2=G)
    rows.append(("core, batch of 1000 (per case)", 1000 / (time.perf_counter() - start)))
    print(f"{'rod solves per second':34} {'':>10}")
    for name, r in rows:
        print(f"{name:34} {r:10.1f}")
    core_cold, bvp_cold = rows[0][1], rows[2][1]
    print(f"\ncore cold / solve_bvp cold: {core_cold / bvp_cold:.1f}x; "
          f"batch / solve_bvp cold: {rows[4][1] / bvp_cold:.0f}x")
    plants()


def plants() -> None:
    """The twins against their streaming rates (real time needs >= 1 x)."""
    from softlab.device.sim.sperling_arm import SperlingArm, _arm_table

    rig = load_rig("sperling-arm")
    start = time.perf_counter()
    arm = SperlingArm(rig, np.random.default_rng(0))
    arm.mechanics.table   # noqa: B018 (build the table once)
    built = time.perf_counter() - start
    print(f"\nsperling-arm: (|M|, F) table of {_arm_table.cache_info().currsize} set(s) built in "
          f"{built:.2f} s (once per process)")
    arm.speeds([0.6, -0.2, 0.3])
    rate_hz = 500.0
    for batch in (1, 10, 50):
        t0 = arm.t
        start = time.perf_counter()
        for k in range(200 // batch):
            times = t0 + (np.arange(batch) + 1 + k * batch) / rate_hz
            arm.outputs(times)
        took = time.perf_counter() - start
        print(f"  batches of {batch:3} samples at 500 Hz: {200 / took:8.0f} samples/s "
              f"= {200 / took / rate_hz:6.1f} x real time")


if __name__ == "__main__":
    main()
