"""The README's command one: `pow3rmap run` with no arguments maps the bundled sample, quietly, to a clean mesh.

The run is a subprocess so that what Open3D's C++ side prints (its warnings go to the process's stdout, not to
Python's logging) is seen as a user sees it. `.ci/run` repeats the check from a wheel in a fresh venv.
"""

import subprocess
import sys

from pow3rmap.testing import mesh_defects


def _run(folder, *args: str) -> str:
    proc = subprocess.run([sys.executable, "-m", "pow3rmap", "run", *args], cwd=folder, capture_output=True,
                          text=True, check=True)
    return proc.stdout + proc.stderr


def test_the_demo_prints_no_warning_and_writes_a_cleaned_mesh(tmp_path):
    output = _run(tmp_path)
    assert "warn" not in output.lower(), output
    assert output.strip().splitlines()[-1].startswith("pow3rmap: 40 frames"), output
    assert all(n == 0 for n in mesh_defects(tmp_path / "runs" / "sample_icl_livingroom1" / "mesh.ply").values())


def test_the_defect_count_sees_a_mesh_that_was_not_cleaned(tmp_path):
    # The check above can fail: marching cubes alone leaves shared-edge duplicates and specks
    # (measured on the sample: 251 duplicate vertices, 102 of 111 pieces under 5 % of the diagonal).
    _run(tmp_path, "-q", "--set", "tsdf.clean=false", "--out", "raw")
    defects = mesh_defects(tmp_path / "raw" / "mesh.ply")
    assert defects["duplicate_vertices"] > 50 and defects["small_components"] > 20, defects
