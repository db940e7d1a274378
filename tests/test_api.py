"""The Python API: ``torchrig.convert(path_or_config, **overrides)`` returns the finished run."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import torchrig
from torchrig.api import ConvertedRun, override_strings
from torchrig.config import ConfigError

ROOT = Path(__file__).resolve().parent.parent
ASSET = ROOT / "tests" / "assets" / "RiggedSimple.glb"


def test_keyword_overrides_become_config_keys():
    assert override_strings({"fit": {"max_helpers": 2}, "run.name": "x y", "sampling.rom": "clips"}) == [
        "fit.max_helpers=2", 'run.name="x y"', 'sampling.rom="clips"']  # fmt: skip
    with pytest.raises(ConfigError, match="names a whole section"):
        override_strings({"fit": 3})


def test_convert_returns_metrics_exports_and_a_runtime_rig(tmp_path, one_thread):
    run = torchrig.convert(
        ASSET,
        sampling={"budget": 40, "per_joint": 6, "test_poses": 8},
        fit={"max_helpers": 1, "max_rounds": 4},
        **{"refine.iterations": 5, "run.progress": False, "run.dir": str(tmp_path / "api"), "evaluate.image": False},
    )
    assert isinstance(run, ConvertedRun) and run.run_dir == tmp_path / "api"
    assert run.config.sampling.budget == 40 and run.config.fit.max_helpers == 1
    assert all(p.is_file() for p in run.exports.values()) and run.report.is_file()
    assert run.metrics["helpers"] == 1 and run.test_rmse_pct == run.metrics["sets"]["test"]["rmse_pct"]
    # the runtime rig is the exported one (rig.glb + controller.onnx)
    rt = run.runtime
    assert rt.num_helpers == 1 and rt.joint_names == json.loads(run.exports["rig.json"].read_text())["joint_names"]
    q = np.tile(np.array([0, 0, 0, 1], dtype=np.float32), (2, rt.num_joints, 1))
    assert rt.deform(q).shape == (2, rt.num_vertices, 3)
    # a bad key is the command line's error, for an asset and for a config file; a TrainConfig takes no overrides
    with pytest.raises(ConfigError, match="fit.max_helperz"):
        torchrig.convert(ASSET, **{"fit.max_helperz": 1})
    with pytest.raises(ConfigError, match="unknown key .fit.max_helperz"):
        torchrig.convert(ROOT / "configs" / "riggedsimple_dqs.yaml", fit={"max_helperz": 1})
    with pytest.raises(ConfigError, match="not to a TrainConfig"):
        torchrig.convert(run.config, fit={"max_helpers": 2})


def test_import_torchrig_still_imports_nothing():
    code = "import sys, torchrig; print('torch' in sys.modules, callable(torchrig.convert), 'torch' in sys.modules)"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert r.stdout.split() == ["False", "True", "True"], r.stderr
