"""The step response of the PI control (``softlab control --plot``, cf. Sperling 2018 Fig. 6.8)."""

from __future__ import annotations

from pathlib import Path


def plot_step_response(result, path: Path, *, force: bool = False) -> Path:
    """Fig. 6.8-like plot: target, measured (and true) tendon length, and the speed command."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    log = result.log
    spec = result.spec
    t = log["t"]
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(7, 5), sharex=True,
                                      gridspec_kw={"height_ratios": [3, 1]})
    for i, name in enumerate(spec.names):
        top.step(t, log["target"][:, i] * 1000, where="post", color=f"C{i}", ls="--",
                 label=f"{name} target")
        top.plot(t, log["measured"][:, i] * 1000, color=f"C{i}",
                 label=f"{name} measured ({spec.measurement.kind})")
        if "truth" in log:
            top.plot(t, log["truth"][:, i] * 1000, color=f"C{i}", ls=":", lw=1.2,
                     label=f"{name} ground truth (simulator)")
        bottom.plot(t, log["speed"][:, i], color=f"C{i}")
    top.set_ylabel("tendon length (mm)")
    top.legend(fontsize=8)
    s = result.results
    if s.get("rise_time_s") is not None:
        from softlab.plots.figures import value_text

        sse = s.get("steady_state_error_m")
        top.set_title(f"rise {s['rise_time_s']:.2f} s, overshoot "
                      f"{(s['overshoot'] or 0) * 100:.1f} %, settling "
                      f"{value_text(s.get('settling_time_s'), '{:.2f} s', 'never (not settled)')}"
                      f", SSE {value_text(None if sse is None else sse * 1000, '{:.2f} mm')}",
                      fontsize=9)
    bottom.set_ylabel("speed u")
    bottom.set_xlabel("time (s)")
    bottom.set_ylim(-1.05, 1.05)
    from softlab.plots.figures import save_png

    return save_png(fig, path, force=force, dpi=110)


__all__ = ["plot_step_response"]
