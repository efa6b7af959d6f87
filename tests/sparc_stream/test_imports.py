"""sparc_stream is the light layer: importing any of it must not pull torch or MuJoCo."""

from __future__ import annotations

import json
import subprocess
import sys

HEAVY = ("torch", "mujoco", "robosuite")

SCRIPT = """
import importlib, json, pkgutil, sys
import sparc_stream
names = sorted(m.name for m in pkgutil.walk_packages(sparc_stream.__path__, "sparc_stream."))
for name in names:
    importlib.import_module(name)
print(json.dumps({"modules": names, "heavy": sorted(m for m in %r if m in sys.modules)}))
"""


def test_no_sparc_stream_module_imports_torch_or_mujoco():
    out = subprocess.run([sys.executable, "-c", SCRIPT % (HEAVY,)], capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout.strip().splitlines()[-1])
    for name in ("sparc_stream.wire", "sparc_stream.keys", "sparc_stream.session",
                 "sparc_stream.telemetry", "sparc_stream.daemon_config", "sparc_stream.config"):
        assert name in result["modules"]
    assert result["heavy"] == [], f"sparc_stream imports {result['heavy']}"
