"""Shape models of soft continuum robots: pure numerics, SI units, vectorized over samples.

``cc``          constant curvature (Webster & Jones 2010): lengths <-> configuration <-> tip
``lvpcc``       two planar arcs with a movable transition (Sorensen & Killpack)
``continuous``  planar continuous curvature of order n (heading c l**n / n!)

Import the module you need, e.g. ``from softlab.models import cc``.
"""
