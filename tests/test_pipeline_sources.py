"""Every kind of source through the whole conversion: baked ``.npz`` samples and a Delta Mush glTF (the demo and
DQS/LBS glTF sources are run by tests/test_pipeline.py and tests/test_demos.py). Small and fast."""

from __future__ import annotations

import json
from pathlib import Path

import torch

from torchrig.config import load_config
from torchrig.pipeline import convert
from torchrig.runtime import RuntimeRig

ROOT = Path(__file__).resolve().parent.parent
FAST = ["sampling.per_joint=8", "sampling.test_poses=16", "fit.max_helpers=1", "fit.max_rounds=6",
        "fit.max_rounds_per_helper=3", "refine.iterations=20", "evaluate.image=false",
        "run.progress=false"]  # fmt: skip


def _check_run(run: Path, kind: str, sets: set[str]) -> dict:
    m = json.loads((run / "metrics.json").read_text())
    assert set(m["sets"]) == sets and m["helpers"] == 1
    for s in m["sets"].values():
        assert all(v == v for v in s.values())  # no NaN
    # the helper rig, through the runtime path, beats the LBS-only refit on the held-out poses
    assert m["sets"]["test"]["rmse"] < 0.9 * m["baseline_lbs"]["test"]["rmse"]
    rig_json = json.loads((run / "export" / "rig.json").read_text())
    assert rig_json["source"]["kind"] == kind and rig_json["helper_names"]
    assert RuntimeRig(run / "export").num_helpers == 1
    return m


def test_baked_npz_source_through_the_pipeline(tmp_path):
    from torchrig.io.gltf import load_gltf
    from torchrig.io.npz import save_baked
    from torchrig.sampling import random_poses

    src = load_gltf(ROOT / "tests" / "assets" / "SimpleSkin.gltf", "dqs", dtype=torch.float64)
    poses = random_poses(src.skeleton, 60, seed=3).to(torch.float64)
    npz = save_baked(tmp_path / "baked.npz", src, poses)
    run = convert(load_config(None, [*FAST, "source.kind=npz", f"source.path={npz}", f"run.dir={tmp_path / 'run'}"]))
    m = _check_run(run, "baked", {"train", "test"})
    assert m["sampling"] == "baked" and m["sets"]["train"]["poses"] + m["sets"]["test"]["poses"] == 60
    assert m["sets"]["test"]["poses"] == 12  # every 5th stored pose held out (sampling.baked_test_fraction=0.2)


def test_delta_mush_gltf_source_through_the_pipeline(tmp_path):
    extra = ["sampling.budget=60", "source.delta_mush_iterations=4", f"run.dir={tmp_path / 'run'}"]
    cfg = load_config(ROOT / "configs" / "riggedsimple_deltamush.yaml", [*FAST, *extra])
    m = _check_run(convert(cfg), "delta_mush", {"train", "test", "clip:animation_0"})
    assert m["source"]["deformer"] == "DeltaMushDeformer" and m["num_vertices"] == 160
