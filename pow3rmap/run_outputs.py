"""A run's output files as they are written: into the staging folder, one after the other, each kept when it was
written whole, then moved into the output folder together (`runner.write_outputs` says which and in what order).

A file that fails costs only itself: no room on the disk, a quota, an empty mesh. It is left out of the output
folder (a writer leaves nothing of a file it did not finish), the others go in, ``summary.json`` names it under
``output_errors`` and `StagedOutputs.error` is the one line that says so, with the space left on the disk.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Callable

from .io.atomic import atomic_path
from .outputs import OutputError, disk_error, remove_staging

# summary.json is written before the products, which it lists as pending, and again after them.
PENDING = "pending: summary.json was written before it"


class StagedOutputs:
    """The files written into ``staging`` (made by `outputs.make_staging`) for the output folder ``out_dir``."""

    def __init__(self, out_dir: Path, staging: Path):
        self.out_dir, self.staging = out_dir, staging
        self.written: list[str] = []
        self.failed: dict[str, str] = {}  # file name: why it is not in the output folder
        self._errors: list[OutputError] = []
        self._kept_staging = False

    def write(self, names: tuple[str, ...], make: Callable[[Path], object]):
        """``make(staging)``, which writes the files ``names`` there; returns what it returned, or None when it
        failed, the files it finished kept (a full disk is an `OSError`, an empty product an `OutputError`)."""
        try:
            result = make(self.staging)
        except OutputError as exc:
            self._failed(names, exc.rule, OutputError(exc.rule, self.out_dir / names[0]))
            return None
        except OSError as exc:  # no room, a quota, a file size limit: the other files are still worth keeping
            error = disk_error(exc, self.out_dir / self._first_missing(names))
            self._failed(names, error.rule, error)
            return None
        self.written += [n for n in names if n not in self.written]
        return result

    def write_text(self, name: str, text: str) -> bool:
        """Write a small text file ``name``; whether it was written."""
        def make(staging: Path) -> bool:
            _write_whole(staging / name, text)
            return True

        return bool(self.write((name,), make))

    def write_summary(self, summary: dict, pending: tuple[str, ...] = ()) -> bool:
        """summary.json, with ``output_errors`` naming the files that failed so far (and ``pending``, those not
        written yet); a later summary replaces an earlier one only when it is written whole."""
        errors = {n: why for n, why in self.failed.items() if n != "summary.json"}  # this one is written now
        errors.update({n: PENDING for n in pending if n not in errors})
        content = {**summary, **({"output_errors": errors} if errors else {})}
        if self.write_text("summary.json", json.dumps(content, indent=2) + "\n"):
            self.failed.pop("summary.json", None)  # an earlier one that failed is replaced
            self._errors = [e for e in self._errors if e.path is None or e.path.name != "summary.json"]
            return True
        return False

    def move_in(self) -> None:
        """Move the files written whole into the output folder (the staging folder itself, by one rename, when
        the output folder does not exist yet: that needs no room on a full disk)."""
        try:
            if not self.out_dir.exists():
                for f in self.staging.iterdir():
                    if f.name not in self.written:
                        f.unlink()
                os.replace(self.staging, self.out_dir)
                return
            for name in self.written:
                os.replace(self.staging / name, self.out_dir / name)
            for name in self.failed:  # a previous run's file (--overwrite) must not pass for this run's
                (self.out_dir / name).unlink(missing_ok=True)
        except OSError as exc:
            self._kept_staging = True
            raise OutputError(f"cannot move the outputs in ({exc.strerror or exc}); the files written are in "
                              f"{self.staging}", self.out_dir) from None

    def discard(self) -> None:
        """Delete the staging folder and whatever is left in it (kept when the outputs could not be moved in)."""
        if not self._kept_staging:
            remove_staging(self.out_dir)

    def error(self) -> OutputError | None:
        """None when every file was written; else one `OutputError` naming the first file that failed and why,
        which others failed and which are in place."""
        if not self._errors:
            return None
        first = self._errors[0]
        missing = f"; not written: {', '.join(self.failed)}" if self.failed else ""
        return OutputError(f"{first.rule}{missing}; in place: {', '.join(self.written) or 'nothing'}", first.path)

    def _failed(self, names: tuple[str, ...], why: str, error: OutputError) -> None:
        self._errors.append(error)
        for name in names:
            if (self.staging / name).is_file():  # finished before the failure (the mesh, not its surface cloud)
                self.written += [name] if name not in self.written else []
            else:
                self.failed[name] = why

    def _first_missing(self, names: tuple[str, ...]) -> str:
        return next((n for n in names if not (self.staging / n).is_file()), names[0])


def _write_whole(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` atomically: a write that fails part-way (a full disk) leaves the previous file."""
    with atomic_path(path) as tmp:
        Path(tmp).write_text(text, encoding="utf-8")

