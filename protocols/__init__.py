"""The built-in protocol files, shipped in the package as ``softlab._protocols``."""
