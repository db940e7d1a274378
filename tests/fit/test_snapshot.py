"""A fit's state kept and put back (torchrig.fit.snapshot)."""

import pytest
import torch
from demo_case import demo_case

from torchrig.fit import SSDSConfig, SSDSFitter
from torchrig.fit.snapshot import copy_tree, restore_snapshot, take_snapshot

pytestmark = [pytest.mark.usefixtures("one_thread"), pytest.mark.numeric]


def test_a_restored_snapshot_is_the_fit_it_was_taken_of_and_a_copy():
    src, P, Y = demo_case("psd_arm", Q=20)
    fitter = SSDSFitter(SSDSConfig(dtype="float64", max_helpers=1, max_rounds_per_helper=2)).fit(src, P, Y)
    info = {"helpers": 1, "loss": 0.5, "rmse": 0.1, "other": 3}
    snap = take_snapshot(fitter, info)
    assert snap["info"] == {"helpers": 1, "loss": 0.5, "rmse": 0.1}  # only the count's numbers
    before = (fitter._sw.state()["logits"].clone(), fitter._helpers.translation.detach().clone())
    with torch.no_grad():  # change the fit after the snapshot: the snapshot must not follow
        fitter._sw.logits.add_(1.0)
        fitter._helpers.translation.add_(1.0)
    later = {"helpers": 2, "loss": 0.1}
    restore_snapshot(fitter, snap, later)
    assert later == {"helpers": 1, "loss": 0.5, "rmse": 0.1}
    assert torch.equal(fitter._sw.state()["logits"], before[0])
    assert torch.equal(fitter._helpers.translation.detach(), before[1])
    assert fitter._cache is None and fitter._fallback is None


def test_copy_tree_copies_nested_tensors():
    x = {"a": [torch.ones(2), {"b": torch.zeros(1)}], "c": 3}
    y = copy_tree(x)
    y["a"][0].add_(1.0)
    y["a"][1]["b"].add_(1.0)
    assert torch.equal(x["a"][0], torch.ones(2)) and torch.equal(x["a"][1]["b"], torch.zeros(1)) and y["c"] == 3
