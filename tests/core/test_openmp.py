"""`import pow3rmap` shortens OpenMP's spin-wait before torch loads it (pow3rmap/__init__.py says why), and leaves
a user's own OpenMP wait settings alone. Checked in fresh processes: the runtime reads them once, at load."""

import os
import subprocess
import sys

import pytest

_PROBE = "import os, pow3rmap, torch; print(os.environ.get('GOMP_SPINCOUNT'))"


def _spin_count(**env: str) -> str:
    clean = {k: v for k, v in os.environ.items() if k not in ("GOMP_SPINCOUNT", "OMP_WAIT_POLICY")}
    proc = subprocess.run([sys.executable, "-c", _PROBE], env={**clean, **env}, capture_output=True, text=True,
                          check=True, timeout=300)
    return proc.stdout.strip()


@pytest.mark.parametrize("env, expected", [({}, "10000"), ({"GOMP_SPINCOUNT": "123"}, "123"),
                                           ({"OMP_WAIT_POLICY": "ACTIVE"}, "None")])
def test_the_spin_count_is_set_unless_the_user_set_a_wait_policy(env, expected):
    assert _spin_count(**env) == expected
