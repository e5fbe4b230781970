"""Watching and inspecting runs without a display server: rerun recordings (optional extra ``viewer``) and a
live page in the browser while a run goes on (optional extra ``viewer-web``)."""
