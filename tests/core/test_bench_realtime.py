"""pow3rmap/tools/bench_realtime.py on a few frames of the bundled sample: every column holds a number that
means what its header says (the timings themselves are the benchmark's business, not a test's)."""

import json

from pow3rmap.testing import BUNDLED_SAMPLE
from pow3rmap.tools.bench_realtime import main


def test_the_benchmark_prints_its_table_and_counts_what_it_ran(tmp_path, capsys):
    out = tmp_path / "rt.json"
    assert main([str(BUNDLED_SAMPLE), "--strides", "1", "2", "--max-frames", "12", "--json", str(out)]) == 0
    table = capsys.readouterr().out  # the --realtime runs' own one-line reports come before it
    assert "\n| stride | FPS | Open3D FPS |" in table and table.count("\n| 1 |") == 1
    rows = json.loads(out.read_text())["rows"]
    assert [r["stride"] for r in rows] == [1, 2]
    for r in rows:
        p, rt = r["pow3rmap"], r["realtime"]
        assert p["frames"] == 12 and p["lost"] == 0 and p["keyframes"] >= 1
        assert p["mode"] == "deferred"  # the sensor front end's default: what a user runs
        assert p["fps"] > 0 and r["open3d_fps"] > 0
        # All three products were written, after the loop; their share is of the loop plus them.
        assert set(p["output_parts_s"]) == {"store", "cloud", "mesh"}
        assert 0 < p["output_share"] < 1
        assert p["stage_ms"]["track"] > 0
        # --realtime on the folder: every frame offered was either processed (12 at most) or dropped.
        assert rt["offered"] >= 12 and 0 <= rt["dropped"] <= rt["offered"] - 1
