"""The in-memory chain (torchrig.chain.convert_in_memory): stage order, callbacks, resume, the refine switch."""

from __future__ import annotations

from contextlib import contextmanager
from pathlib import Path

import torch

from torchrig import stages
from torchrig.chain import STAGES, ChainCallbacks, Resume, convert_in_memory
from torchrig.config import load_config
from torchrig.pipeline import load_source

ASSET = Path(__file__).resolve().parent / "assets" / "SimpleSkin.gltf"  # 10 vertices, 2 joints
TINY = ["source.kind=gltf", f"source.path={ASSET}", "sampling.budget=30", "sampling.per_joint=6",
        "sampling.test_poses=8", "fit.max_helpers=1", "fit.max_rounds=4", "refine.iterations=5",
        "run.progress=false"]  # fmt: skip


class Recorder(ChainCallbacks):
    def __init__(self):
        self.events: list[str] = []

    @contextmanager
    def stage(self, name: str):
        self.events.append(f"begin {name}")
        yield
        self.events.append(f"end {name}")

    def on_rom(self, table: dict) -> None:
        self.events.append(f"rom {table['rom']}")

    def on_sampled(self, sets) -> None:
        self.events.append("sampled")

    def on_fit_round(self, fitter, info: dict) -> None:
        self.events.append("round")

    def on_fitted(self, fit, restored: bool) -> None:
        self.events.append(f"fitted restored={restored}")
        self.state = fit.fitter.state_dict()


def test_the_chain_runs_the_stages_in_order_and_calls_back():
    cfg = load_config(None, TINY)
    rec = Recorder()
    out = convert_in_memory(load_source(cfg), cfg, rec)
    ev = [e for e in rec.events if e != "round"]
    assert ev == ["rom skeleton", "begin sampling", "sampled", "end sampling", "begin fit", "fitted restored=False",
                  "end fit", "begin controller", "end controller", "begin refine", "end refine"]  # fmt: skip
    assert rec.events.count("round") == len(out.fit_history) > 0
    assert [e.split()[1] for e in rec.events if e.startswith("begin")] == list(STAGES)
    assert out.refined and out.converted is not out.controlled and out.controlled.rig.num_helpers == 1
    assert out.sets.train.poses.shape[0] == 30 and out.sets.test_poses.shape[0] == 8

    # resumed with the sets and the finished fit: neither is computed again, the controller is the same
    rec2 = Recorder()
    again = convert_in_memory(load_source(cfg), cfg, rec2, Resume(out.sets, rec.state, fit_done=True), refine=False)
    assert "sampled" not in rec2.events and "round" not in rec2.events and "fitted restored=True" in rec2.events
    assert "begin refine" not in rec2.events and not again.refined and again.converted is again.controlled
    assert torch.equal(again.controlled.module.effective_coef(), out.controlled.module.effective_coef())
    a = stages.error_table(again.controlled, {"test": (out.sets.test_poses, out.sets.test_vertices)}, 1.0)
    b = stages.error_table(out.controlled, {"test": (out.sets.test_poses, out.sets.test_vertices)}, 1.0)
    assert a == b


def test_the_sample_stage_applies_the_range_of_motion():
    cfg = load_config(None, [*TINY, "sampling.limits.swing=10", "sampling.limits.twist=5"])
    src = load_source(cfg)
    before = src.skeleton.limits.swing.clone()
    out = convert_in_memory(src, cfg, refine=False)
    assert not torch.equal(src.skeleton.limits.swing, before)
    assert torch.allclose(src.skeleton.limits.swing, torch.full_like(before, torch.pi / 18))
    # every training and held-out pose lies within the 10 degree cone (the swing of its rotation)
    for q in (out.sets.train.poses, out.sets.test_poses):
        xyz = q[..., :3].norm(dim=-1)
        assert float(2 * torch.atan2(xyz, q[..., 3].abs()).max()) <= torch.pi / 18 * 1.5 + 1e-4
