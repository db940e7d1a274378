"""Package-level promises: a light import, a version, every module importable."""

import importlib
import pkgutil
import subprocess
import sys

import torchrig

HEAVY = ["pygltflib", "onnx", "onnxruntime", "onnxscript", "sklearn", "trimesh", "tensorboard", "matplotlib",
         "scipy", "yaml", "tqdm"]  # fmt: skip


def test_import_torchrig_is_light():
    code = f"import sys, torchrig; print(','.join(m for m in {HEAVY!r} if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "", f"`import torchrig` pulled in: {out}"


def test_version():
    assert isinstance(torchrig.__version__, str) and torchrig.__version__.count(".") == 2


def test_every_module_imports():
    for info in pkgutil.walk_packages(torchrig.__path__, "torchrig."):
        if info.name.startswith("torchrig.baselines"):  # optional extra: imports py_dem_bones lazily anyway
            continue
        importlib.import_module(info.name)
