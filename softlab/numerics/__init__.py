"""The numerics layer: pure computation on arrays, no devices, no files, no clocks.

``contact`` (contact features, the bounding sphere, classifiers), ``control`` (the PI law, the
moving average, step-response metrics), ``calibration`` (sensor calibration fits and their
application), ``metrics`` (estimation errors). ``softlab.models`` (robot models) and
``softlab.estimators`` (shape estimators over a session) belong to the same layer.
"""
