#!/usr/bin/env bash
# Regenerate the figures in docs/figures/ on the current simulated twins (virtual time, seeded).
# Usage: bash docs/figures/make_figures.sh  (from the repository root; about a minute)
set -euo pipefail
S=${SOFTLAB:-.venv/bin/softlab}
out=docs/figures
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
arm="sim://sperling-arm?seed=3&clock=virtual"
# softlab plot of a shipped replay
$S plot data/replays/sperling-arm-pull.h5 -o "$out/plot-sperling-arm-pull.png" --force
# the open-loop circle (Sperling 2018 Fig. 6.6)
$S move --device "$arm" --trajectory protocols/circle.toml -o "$work/c.h5" \
    --plot "$out/move-circle.png" --force
# hysteresis loops of a short sperling-cycles calibration
$S calibrate -d "sim://sperling-arm?seed=1&clock=virtual" -p sperling-cycles --cycles 2 \
    --steps 4 -o "$work/cal.h5" --plot "$work/cal" --force > /dev/null
cp "$work/cal/hysteresis-loops.png" "$out/hysteresis-loops.png"
# Sorensen & Killpack Fig. 6: per-configuration box plots of the 56 configurations
$S record-protocol protocols/lvpcc-56.toml -o "$work/l.h5" --device "sim://lvpcc-joint?clock=virtual" \
    --force > /dev/null
$S configuration-errors "$work/l.h5" --plot "$out/fig6-lvpcc-56.png" --force > /dev/null
# Sperling 2018 Figs. 6.4-6.5: the taut circle tracked by the stretch sensors (working-space calibration)
$S calibrate -d "sim://sperling-arm?seed=1&clock=virtual" -p sperling-workspace -o "$work/ws.h5" \
    --force > /dev/null
$S move --device "$arm" --trajectory protocols/circle-taut.toml -o "$work/t.h5" --force > /dev/null
$S tracking "$work/t.h5" --calibration "$work/ws.h5" --plot "$work/trk" > /dev/null
cp "$work/trk/fig6-4-circle-top.png" "$out/circle-taut-fig6-4.png"
cp "$work/trk/fig6-5-circle-time.png" "$out/circle-taut-fig6-5.png"
# the growing-robot paper Figs. 3-4: static steering and the continuous-curvature fit
$S steer protocols/growing-steering.toml -d "sim://growing-robot?seed=2&clock=virtual" \
    -o "$work/s.h5" --force > /dev/null
$S fit "$work/s.h5" --plot "$work/fit" > /dev/null
cp "$work/fit/fig3-steering-fit.png" "$out/growing-fig3.png"
cp "$work/fit/fig4-cable-pull.png" "$out/growing-fig4.png"
echo "figures written to $out"
