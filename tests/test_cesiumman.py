"""CesiumMan.glb (glTF sample "CesiumMan", (c) 2017 Cesium, CC BY 4.0; tests/assets/ATTRIBUTION.md): a real
character, rigged in a DCC tool, through the whole conversion as a DQS and a Delta Mush source."""

import json
from pathlib import Path

import pytest
import torch

from torchrig.config import load_config
from torchrig.pipeline import convert, load_source

ROOT = Path(__file__).resolve().parent.parent
pytestmark = [pytest.mark.usefixtures("one_thread"), pytest.mark.filterwarnings("ignore:.*translation channel")]


@pytest.mark.parametrize("deformer", ["dqs", "deltamush"])
def test_the_character_configs_load_the_asset_as_their_source(deformer):
    cfg = load_config(ROOT / "configs" / f"cesiumman_{deformer}.yaml")
    assert (cfg.fit.max_helpers, cfg.fit.max_influences) == (8, 4)
    src = load_source(cfg)
    assert (src.num_vertices, src.num_joints) == (3273, 19)
    rest = src.skeleton.rest_rotations[None]
    with torch.no_grad():
        assert torch.allclose(src.deform(rest)[0], src.rest_vertices(), atol=1e-4 * float(src.bbox_diagonal()))


def test_a_small_cesiumman_dqs_conversion_reports_its_helpers_and_beats_lbs(tmp_path):
    overrides = [f"run.dir={tmp_path / 'run'}", "run.progress=false", "sampling.budget=200", "sampling.test_poses=40",
                 "fit.max_helpers=2", "refine.iterations=30", "evaluate.image=false"]  # fmt: skip
    run = convert(load_config(ROOT / "configs" / "cesiumman_dqs.yaml", overrides))
    m = json.loads((run / "metrics.json").read_text())
    names = json.loads((run / "export" / "rig.json").read_text())["joint_names"]
    fit = m["fit"]
    assert [h["parent"] for h in fit["helpers"]] == [names[h["parent_index"]] for h in fit["helpers"]]
    assert len(fit["helpers"]) == m["helpers"] == 2 and all(h["region_size"] > 0 for h in fit["helpers"])
    assert len(fit["heldback_rmse_pct"]) == 3 and all(e is not None and e > 0 for e in fit["heldback_rmse_pct"])
    assert fit["per_pose_train_rmse_pct"] > 0 and fit["controller_loss_ratio"] >= 0.5
    # the helpers pay on held-out poses through the runtime path (rig.glb + controller.onnx)
    assert m["sets"]["test"]["rmse_pct"] < m["baseline_lbs"]["test"]["rmse_pct"]
