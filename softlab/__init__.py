"""softlab: a lab toolkit for soft continuum robots."""

__version__ = "0.1.0"
