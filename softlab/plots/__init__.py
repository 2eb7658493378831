"""The one home of softlab's matplotlib output (PNG figures).

* :mod:`softlab.plots.figures`: the shared helpers (``pyplot`` with the Agg backend, ``save_png``
  through ``store.atomic_output``, the ``nan``/``inf`` text guard) and the session figures
  (``softlab plot``, the hysteresis loops of ``softlab calibrate``, the move figure);
* :mod:`softlab.plots.estimates`: the figures of an estimate report (``softlab estimate --plots``).

matplotlib is imported inside the functions that draw, never at ``import softlab.cli``.
"""
