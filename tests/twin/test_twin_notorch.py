"""The runtime side of the twin (lift, twinfile, rls) never imports torch."""

from __future__ import annotations

import subprocess
import sys

CODE = """
import sys
import numpy as np
from cellrt.twin import lift, rls, twinfile
import cellrt.cli.twin_commands
t = twinfile.load(sys.argv[1])
z = t.lift(np.linspace(0.0, 10.0, 8))
x = t.decode(t.step(z, np.array([-10.0, -5.0, 1.0, 0.0, 0.0])))
r = rls.Rls(t.B)
r.update_from_measurement(t, np.zeros(8), np.ones(5), x)
assert z.shape == (t.d_z,) and x.shape == (8,)
bad = sorted(m for m in sys.modules if m == "torch" or m.startswith("torch."))
print("TORCH" if bad else "CLEAN", bad[:3])
"""


def test_runtime_modules_do_not_import_torch(twin_path) -> None:
    r = subprocess.run(
        [sys.executable, "-c", CODE, str(twin_path)], capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("CLEAN"), r.stdout
