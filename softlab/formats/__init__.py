"""File formats above the store: what a calibration file and a contact model hold, and how they
are written (whole files through :func:`softlab.store.atomic_output`) and read back."""
