"""The first call of a control-loop path imports nothing heavy.

``torch.broadcast_shapes`` imports sympy and mpmath on its first call (about 490 modules, 0.4 s
here): inside the dynamics fast path that was a 0.38 s first tick of every study session. The
dynamics and the kernels use ``numpy.broadcast_shapes`` instead; this checks, in a fresh
interpreter, that the first calls of every dynamics backend and of the batched SE-ARD kernel leave
sympy unimported."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ASSETS = Path(__file__).resolve().parents[2] / "envs" / "assets"

SCRIPT = r"""
import json, sys
import torch
from rehyb_torch.dynamics import load_dynamics
from rehyb_torch.gp.kernels import se_ard_kernel
before = "sympy" in sys.modules
xml = sys.argv[1]
out = {"before": before}
for backend in ("pinocchio", "mujoco", "torch"):
    dyn = load_dynamics(xml, backend)
    q = torch.zeros(3, dyn.dof, dtype=torch.float64)
    dyn.inverse_dynamics(q, q, q)
    dyn.inertia(q[0])
    out[backend] = "sympy" in sys.modules
x = torch.rand(2, 5, 3, dtype=torch.float64)
se_ard_kernel(x, x, torch.ones(3, dtype=torch.float64), torch.tensor(1.0, dtype=torch.float64))
out["kernel"] = "sympy" in sys.modules
print(json.dumps(out))
"""


def test_first_dynamics_and_kernel_calls_do_not_import_sympy() -> None:
    r = subprocess.run([sys.executable, "-c", SCRIPT, str(ASSETS / "exo_arm.xml")], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    got = json.loads(r.stdout.strip().splitlines()[-1])
    assert got == {"before": False, "pinocchio": False, "mujoco": False, "torch": False, "kernel": False}
