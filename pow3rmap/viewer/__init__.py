"""Watching and inspecting runs without a display server: rerun recordings (optional extra ``viewer``)."""
