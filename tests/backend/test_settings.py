"""The backend's auto settings: `resolve_settings` is a pure function of the section, the front end's
declarations and the device, and `Backend.resolved` is its JSON-serialisable dict."""

import dataclasses
import json

import pytest
import torch

from pow3rmap.backend.settings import ResolvedSettings, resolve_settings
from pow3rmap.config import BackendConfig

CPU = torch.device("cpu")
SENSOR = dict(solve_policy="on_loop", metric_depth=True, pixel_stride=4, correspondences=2000, concurrent=True)
NETWORK = dict(solve_policy="every_keyframe", metric_depth=False, pixel_stride=1, correspondences=0, concurrent=False)


def test_auto_follows_the_front_end():
    sensor = resolve_settings(BackendConfig(), **SENSOR, device=CPU)
    assert sensor == ResolvedSettings(mode="deferred", solve="on_loop", scale="fixed", pixel_stride=4, max_correspondences=2000,
                                      solve_on="host")
    assert not sensor.every_keyframe and sensor.fix_scale
    network = resolve_settings(BackendConfig(), **NETWORK, device=CPU)
    # A front end's 0 correspondences is "every correspondence": None.
    assert network == ResolvedSettings(mode="single", solve="every_keyframe", scale="free", pixel_stride=1, max_correspondences=None,
                                       solve_on="host")
    assert network.every_keyframe and not network.fix_scale


def test_configured_values_win_over_the_front_end():
    cfg = BackendConfig(mode="single", solve="every_keyframe", scale="free", pixel_stride=2, max_correspondences=0,
                        solve_on="device")
    r = resolve_settings(cfg, **SENSOR, device=CPU)
    assert r == ResolvedSettings(mode="single", solve="every_keyframe", scale="free", pixel_stride=2, max_correspondences=None,
                                 solve_on="device")
    r = resolve_settings(dataclasses.replace(cfg, scale="fixed", max_correspondences=500), **NETWORK, device=CPU)
    assert r.scale == "fixed" and r.max_correspondences == 500
    assert resolve_settings(BackendConfig(mode="thread"), **NETWORK, device=CPU).mode == "thread"


def test_deferred_work_needs_a_front_end_that_can_track_beside_it():
    # A two-view front end's edges are network passes, and the network is tracking's: its keyframe work cannot
    # run beside tracking, so asking for it is a configuration error, not a silent single.
    from pow3rmap.errors import ConfigError

    with pytest.raises(ConfigError, match="backend.mode deferred needs a front end"):
        resolve_settings(BackendConfig(mode="deferred"), **NETWORK, device=CPU)
    assert resolve_settings(BackendConfig(mode="deferred"), **SENSOR, device=CPU).mode == "deferred"


def test_deferred_work_is_the_default_on_a_cpu_only():
    # Measured on two CPU cores; a CUDA run keeps single until a GPU measures deferred.
    assert resolve_settings(BackendConfig(), **SENSOR, device=torch.device("cuda")).mode == "single"
    assert resolve_settings(BackendConfig(mode="deferred"), **SENSOR, device=torch.device("cuda")).mode == "deferred"


def test_solve_on_auto_follows_the_device():
    assert resolve_settings(BackendConfig(), **SENSOR, device=torch.device("cuda")).solve_on == "device"
    assert resolve_settings(BackendConfig(solve_on="host"), **SENSOR, device=torch.device("cuda")).solve_on == "host"


def test_the_result_is_frozen_and_its_dict_is_json():
    r = resolve_settings(BackendConfig(), **SENSOR, device=CPU)
    with pytest.raises(dataclasses.FrozenInstanceError):
        r.solve = "every_keyframe"
    d = r.as_dict()
    assert json.loads(json.dumps(d)) == d
    assert d == {"mode": "deferred", "solve": "on_loop", "scale": "fixed", "pixel_stride": 4, "max_correspondences": 2000,
                 "solve_on": "host"}


def test_the_backend_exposes_what_auto_became():
    from pow3rmap.config import load_config
    from pow3rmap.pipeline import Pipeline

    pipeline = Pipeline(load_config(None, ["model.name=sensor"]), CPU)
    # Every setting left 'auto' by the defaults, as the sensor front end on a CPU resolves it (docs/backend.md): the
    # deferred worker (measured faster on a CPU), a solve on loops only (consecutive edges hold ICP's estimates),
    # the scale held (metric depth), every 4th pixel and 1024 correspondences per direction, solved on the host.
    assert pipeline.backend.resolved == {"mode": "deferred", "solve": "on_loop", "scale": "fixed", "pixel_stride": 4,
                                         "max_correspondences": 1024, "solve_on": "host"}
    assert json.loads(json.dumps(pipeline.backend.resolved)) == pipeline.backend.resolved  # summary.json holds it
    pipeline.finish()
