"""Importing the engine's modules stays cheap: no torch, trimesh or other heavy packages.

The pipeline's cached reruns only read files and settings; loading torch alone would cost them
about a second. The check runs in a fresh interpreter because this test process has torch loaded.
"""

import subprocess
import sys

LIGHT = [
    "fusereg.correspondence.maps",
    "fusereg.fuse",
    "fusereg.flow.cache",
    "fusereg.embedding",
    "fusereg.landmarks.format",
    "fusereg.shapes",
    "fusereg.flow",
    "fusereg.flow.config",
    "fusereg.flow.shape_flow",
]
HEAVY = ["torch", "trimesh", "open3d", "pyvista", "potpourri3d"]


def test_engine_modules_import_without_heavy_packages():
    code = (
        "import sys\n"
        f"for name in {LIGHT!r}: __import__(name)\n"
        "from fusereg.flow.shape_flow import ShapeFlow\n"
        "assert isinstance(ShapeFlow, type)\n"
        f"print(','.join(m for m in {HEAVY!r} if m in sys.modules))\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=False)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "", f"imported heavy packages: {proc.stdout.strip()}"
