"""Test hook for `pow3rmap run` subprocesses: hold the run inside its frame loop until a signal comes.

A test that interrupts a run (Ctrl-C, SIGTERM) must do it after some frames are processed and before the last,
on any machine, loaded or not: so it waits for an event, not a time. With this folder on PYTHONPATH and
POW3RMAP_TEST_HOLD_EVENT naming a file, a ``pow3rmap ... run`` process creates that file once
POW3RMAP_TEST_HOLD_AFTER frames (default 1) are processed, then waits for a signal, whose handler raises
(KeyboardInterrupt or Terminated) as it would anywhere in the loop; with POW3RMAP_TEST_RELEASE_EVENT naming a
file it waits for that file instead and then goes on (a test looks at a run in progress, e.g. its live page).
See `pow3rmap.testing.held_run_env`.

With POW3RMAP_TEST_FILE_SIZE_LIMIT set to a number of bytes, no file the process writes may grow past it
(RLIMIT_FSIZE; SIGXFSZ ignored, so a write past it fails with EFBIG as on a disk that is full): a full disk, for
the real writers (Open3D's included), without root. See `pow3rmap.testing.full_disk_env`.
"""

import importlib.abc
import importlib.machinery
import os
import signal
import sys
import time

_EVENT = os.environ.get("POW3RMAP_TEST_HOLD_EVENT")
_AFTER = int(os.environ.get("POW3RMAP_TEST_HOLD_AFTER", "1"))
_RELEASE = os.environ.get("POW3RMAP_TEST_RELEASE_EVENT")  # when set: wait for this file instead, then go on


def _hold(pipeline_class) -> None:
    process = pipeline_class.process

    held = [False]

    def held_process(self, read):
        outcome = process(self, read)
        if len(self.results) >= _AFTER and not held[0]:
            held[0] = True
            with open(_EVENT, "w"):
                pass
            if _RELEASE:  # the test looks at the running process, then lets it finish
                while not os.path.exists(_RELEASE):
                    time.sleep(0.05)
                return outcome
            while True:  # until a signal's handler raises
                signal.pause()
        return outcome

    pipeline_class.process = held_process


class _PatchPipelineOnImport(importlib.abc.MetaPathFinder):
    """Patches pow3rmap.pipeline when the run imports it (pow3rmap is not importable yet at start-up: the
    working directory joins sys.path after this module runs)."""

    def find_spec(self, name, path, target=None):
        if name != "pow3rmap.pipeline":
            return None
        sys.meta_path.remove(self)
        spec = importlib.machinery.PathFinder.find_spec(name, path)
        exec_module = spec.loader.exec_module

        def exec_and_patch(module):
            exec_module(module)
            _hold(module.Pipeline)

        spec.loader.exec_module = exec_and_patch
        return spec


if _EVENT and "pow3rmap" in sys.orig_argv and "run" in sys.orig_argv:
    sys.meta_path.insert(0, _PatchPipelineOnImport())

_FILE_SIZE_LIMIT = os.environ.get("POW3RMAP_TEST_FILE_SIZE_LIMIT")
if _FILE_SIZE_LIMIT:
    import resource

    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (int(_FILE_SIZE_LIMIT), resource.getrlimit(resource.RLIMIT_FSIZE)[1]))
