"""difflight's version (read by pyproject.toml's build and written into every result)."""

__version__ = "0.2.0"
