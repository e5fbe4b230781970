"""Loaded by pytest before any test module: pow3rmap is imported first, so that its OpenMP wait setting
(pow3rmap/__init__.py) is in place before a test module's own ``import torch`` loads the runtime."""

import pow3rmap  # noqa: F401
