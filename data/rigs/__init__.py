"""The built-in rig files, shipped in the package as ``softlab._rigs``."""
