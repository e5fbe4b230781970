"""The package's version, in a module of its own: the root package re-exports the public API, so nothing else may
import the root (docs/design.md, "Layering")."""

__version__ = "0.1.0"
