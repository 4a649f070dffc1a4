"""The ``monopair`` command line: one entry point for every tool of the project."""

__version__ = "0.1.0"
