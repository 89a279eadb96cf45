"""The batched converged benchmark's split of a batch into lane groups and devices
(``benchmarks.converged.jax_batched``): every trajectory computed once, on its own key,
whatever the lane width, the padding and the number of devices."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import numpy as np

from conftest import ROOT

#: Run in a process of 2 CPU devices: 3 trajectories as lane groups of 2 (padded to 4: one
#: group per device, shard_map), and 6 as 3 groups of 2 (3 groups do not divide over 2
#: devices: all on one).
SPLIT = """
import json, os, sys
from jaxusv import xla_flags
xla_flags.apply()
os.environ["XLA_FLAGS"] += " --xla_force_host_platform_device_count=2"
import jax
jax.config.update("jax_enable_x64", True)
from benchmarks.converged import jax_batched
out = {str(n): jax_batched("nttc", 0.1, n, 1, 2) for n in (3, 6)}
json.dump({k: {f: v[f] for f in ("devices", "lane", "rms_tau", "final_eta", "steps_accepted", "steps_rejected", "lockstep_waste")}
           for k, v in out.items()}, sys.stdout)
"""


def test_batched_benchmark_splits_lane_groups_over_devices_without_mixing_trajectories():
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([ROOT, os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.run([sys.executable, "-c", SPLIT], cwd=ROOT, env=env, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-2000:]
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    split, whole = res["3"], res["6"]
    assert (split["devices"], split["lane"]) == (2, 2)
    assert (whole["devices"], whole["lane"]) == (1, 2)
    assert np.shape(split["rms_tau"]) == (3, 3) and np.shape(whole["rms_tau"]) == (6, 3)
    # Trajectories 0-2, in order, once each (the padded fourth lane of the split run dropped).
    # The two programs differ (a lane group per device, three on one), and so does their
    # rounding: the saturated, chattering inputs at ~1e-7, the final pose (an integral) at
    # ~1e-10 (yaw: the chattering moment), while different wave keys move it by ~1e-5.
    got, want = np.asarray(split["final_eta"]), np.asarray(whole["final_eta"])
    np.testing.assert_allclose(got, want[:3], rtol=0, atol=1e-8)
    np.testing.assert_allclose(split["rms_tau"], whole["rms_tau"][:3], rtol=1e-5)
    apart = min(np.max(np.abs(want[i] - want[j])) for i in range(6) for j in range(i))
    assert apart > 1e-6, apart  # every trajectory its own wave key
    assert 0 <= split["lockstep_waste"] < 1 and 0 <= whole["lockstep_waste"] < 1
