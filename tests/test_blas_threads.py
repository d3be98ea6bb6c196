"""Every process of the system runs numpy's and scipy's BLAS on one thread (shared/__init__.py), unless
the user sets OPENBLAS_NUM_THREADS: checked in fresh processes of each entry point, by threadpoolctl."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from stacks import ROOT

ENTRY_POINTS = ("services.controller.loop", "services.plant_sim.loop", "services.config_api.app", "services.view",
                "cli.main", "bench.loop")


def blas_threads(module: str, **env: str) -> list[int]:
    """The thread count of every BLAS pool in a fresh process that imported ``module``, then numpy and scipy."""
    code = (f"import {module}, numpy, scipy.linalg, json; from threadpoolctl import threadpool_info; "
            "print(json.dumps([p['num_threads'] for p in threadpool_info() if p['user_api'] == 'blas']))")
    clean = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")}
    done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env={**clean, **env}, capture_output=True,
                          text=True, timeout=120, check=True)
    return json.loads(done.stdout.splitlines()[-1])


@pytest.mark.parametrize("module", ENTRY_POINTS)
def test_each_entry_point_runs_its_blas_on_one_thread(module):
    threads = blas_threads(module)
    assert threads and all(n == 1 for n in threads), threads  # numpy's OpenBLAS and scipy's


def test_the_users_own_setting_is_kept():
    assert set(blas_threads("services.controller.loop", OPENBLAS_NUM_THREADS="2")) == {2}
