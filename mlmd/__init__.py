"""mlmd: a robot cell controller that learns a pick-and-place task from one human demonstration."""

from mlmd.hookspecs import hookimpl

__all__ = ["__version__", "hookimpl"]
__version__ = "0.1.0"
