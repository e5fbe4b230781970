"""`tools/gpu_check.sh`'s summary (`pow3rmap.tools.gpu_report`): numbers from the steps' files, failures as such."""

import json

from pow3rmap.tools.gpu_report import main, rows


def test_the_report_reads_each_steps_files_and_shows_failed_steps(tmp_path, capsys):
    (tmp_path / "environment.txt").write_text("NVIDIA H100 80GB HBM3, 81559 MiB, 580\ntorch 2.11 cuda 13.0 True\n"
                                              "have cholespy\nlack open3d\n")
    (tmp_path / "syncs.status.json").write_text(json.dumps({"rc": 0, "seconds": 20}))
    (tmp_path / "syncs.log").write_text("CUDA synchronisations per tracked frame: [2, 1, 2]\n1 passed\n")
    (tmp_path / "network.status.json").write_text(json.dumps({"rc": 124, "seconds": 150}))
    (tmp_path / "network.json").write_text(json.dumps({"variants": {"bf16": {"track": {
        "median_ms": 7.25, "ratio_vs_fp32": 0.4}}}}))
    (tmp_path / "backend.log").write_text("torch 2.11, 16 threads, device cuda\n\n500 keyframes (3493 unknowns), "
                                          "1500 edges, 9000000 correspondences:\n  path           system  solve s "
                                          "vs host  it\n  device         dense    0.081  0.05×   4\n")
    table = {quantity: (measured, goal) for quantity, measured, goal in rows(tmp_path)}
    assert table["packages missing there"][0] == "open3d"
    assert table["syncs per tracked frame (torch's count)"] == ("max 2, [2, 1, 2]", "<= 2")
    assert table["step network"][0] == "timed out, 150 s"  # a step killed at its limit is said to be
    assert table["network pass, bf16 (track)"][0].startswith("7.25 ms median")
    assert table["step backend"][0] == "not run"
    assert table["backend solve, 500 keyframes, device"] == ("dense 0.081 0.05× 4", "<= 100 ms at 500")
    assert main([str(tmp_path)]) == 0 and "quantity" in capsys.readouterr().out
    assert main([str(tmp_path / "absent")]) == 2
