"""``fit.replace_min_gain``: a helper that does not lower the held-back error is replaced (torchrig.fit.replacement)."""

import pytest
import torch
from demo_case import demo_case, resumed_fit

from torchrig.configtools import ConfigError
from torchrig.fit import SSDSConfig, SSDSFitter
from torchrig.fit.summary import fit_summary

D = torch.float64

pytestmark = [pytest.mark.usefixtures("one_thread"), pytest.mark.numeric]  # numeric: rerun under MKL_CBWR


def _case(name="psd_arm", Q=30, angle=0.9, seed=0):
    return demo_case(name, Q, angle, seed, dtype=D)


def _cfg(**kw):
    """A short fit of three helpers, every one kept unless ``replace_min_gain`` is given (then with any number of
    training poses: 27 for psd_arm's 27 pose features)."""
    base = {"dtype": "float64", "max_helpers": 3, "max_rounds_per_helper": 3, "replace_min_gain": None}
    return SSDSConfig(**{**base, "replace_min_poses_per_feature": 0.0, **kw})


def test_a_threshold_no_helper_misses_changes_nothing():
    src, P, Y = _case()
    plain = SSDSFitter(_cfg()).fit(src, P, Y)
    lenient = SSDSFitter(_cfg(replace_min_gain=-1.0)).fit(src, P, Y)
    assert [h["loss"] for h in lenient.history_] == [h["loss"] for h in plain.history_]
    assert torch.equal(lenient.rig_.helper_parents, plain.rig_.helper_parents)
    assert not any("helper_rejected" in h or h.get("rejected") for h in lenient.history_)


def test_helpers_below_the_threshold_are_replaced_away_from_their_parent_then_the_fit_stops():
    src, P, Y = _case()
    plain = SSDSFitter(_cfg()).fit(src, P, Y)
    gains = [h["heldback_gain"] for h in plain.history_ if "heldback_gain" in h]
    assert len(gains) == 3
    fit = SSDSFitter(_cfg(replace_min_gain=0.999, replace_retries=1)).fit(src, P, Y)  # none gains 99.9 %
    rejected = [h["helper_rejected"] for h in fit.history_ if "helper_rejected" in h]
    assert len(rejected) == 2 and fit.rig_.num_helpers == 0  # the first helper and one retry, then the stop
    assert rejected[0]["parent"] != rejected[1]["parent"]  # the retry was seeded away from the first one's joint
    assert all(r["heldback_gain"] < 0.999 and r["helpers"] == 1 for r in rejected)
    last = fit.history_[-1]
    assert fit.stop_reason_ == "helper_gain" and "2 helpers in a row gained less than" in last["stop_detail"]
    # the fit was put back to the state before the first helper: the LBS-only fit of the same rounds
    first = next(i for i, h in enumerate(plain.history_) if "parent" in h)
    assert last["loss"] == pytest.approx(plain.history_[first]["loss"], rel=1e-12)
    rmse = float(((fit.reconstruct() - Y) ** 2).sum(-1).mean().sqrt())
    assert rmse == pytest.approx(last["rmse"], rel=1e-9)
    summary = fit_summary(fit, Y, float(src.bbox_diagonal()), controller_train_rmse_pct=None)
    assert summary["helpers"] == [] and [r["parent_index"] for r in summary["rejected_helpers"]] == [
        r["parent"] for r in rejected
    ]


def test_every_kept_helper_pays_and_the_report_lists_the_kept_ones():
    src, P, Y = _case()
    plain = SSDSFitter(_cfg()).fit(src, P, Y)
    gains = sorted(h["heldback_gain"] for h in plain.history_ if "heldback_gain" in h)
    threshold = 0.5 * (gains[0] + gains[1])  # between the two smallest gains: at least one helper is replaced
    fit = SSDSFitter(_cfg(replace_min_gain=threshold, replace_retries=2)).fit(src, P, Y)
    assert any("helper_rejected" in h for h in fit.history_)
    summary = fit_summary(fit, Y, float(src.bbox_diagonal()), controller_train_rmse_pct=None)
    kept = summary["helpers"]
    assert len(kept) == fit.rig_.num_helpers and [h["parent_index"] for h in kept] == fit.rig_.helper_parents.tolist()
    assert all(h["heldback_gain"] >= threshold for h in kept)
    curve = [e for e in summary["heldback_rmse_pct"] if e is not None]
    assert curve == sorted(curve, reverse=True) and len(curve) == fit.rig_.num_helpers + 1  # monotone in H


def test_replacement_resumes_to_the_uninterrupted_result():
    src, P, Y = _case()
    plain = SSDSFitter(_cfg()).fit(src, P, Y)
    gains = sorted(h["heldback_gain"] for h in plain.history_ if "heldback_gain" in h)
    cfg = _cfg(replace_min_gain=0.5 * (gains[0] + gains[1]))
    full = SSDSFitter(cfg).fit(src, P, Y)
    stop = next(i for i, h in enumerate(full.history_) if "helper_rejected" in h) + 1  # just after a rejection
    resumed = resumed_fit(cfg, stop, src, P, Y)
    assert [h["loss"] for h in resumed.history_] == [h["loss"] for h in full.history_]
    assert torch.equal(resumed.rig_.helper_parents, full.rig_.helper_parents)
    assert torch.equal(resumed.rig_.weight_values, full.rig_.weight_values)


def test_replacement_settings_are_validated_and_budget_their_rounds():
    for kw, field in [
        ({"replace_min_gain": 2.5}, "replace_min_gain"),
        ({"replace_retries": -1}, "replace_retries"),
        ({"replace_min_poses_per_feature": -1}, "replace_min_poses_per_feature"),
    ]:
        with pytest.raises(ConfigError, match=field):
            SSDSConfig(**kw).validate()
    assert _cfg().round_budget() == (3 + 1) * 3 and _cfg().round_budget(2) == (3 + 1 + 2) * 3  # 2 replaced
    default = SSDSConfig()
    assert default.replace_min_gain == -0.02 and default.replaces_helpers(2.0) and not default.replaces_helpers(1.9)
    assert not SSDSConfig(max_helpers="auto").replaces_helpers(100)  # auto has its own rule


def test_too_few_heldback_poses_keep_every_helper_and_say_so(caplog):
    src, P, Y = _case()  # 30 poses, 27 not held back for psd_arm's 27 pose features: 1.0 per feature < 2.0
    cfg = _cfg(replace_min_gain=0.999, replace_min_poses_per_feature=2.0)
    with caplog.at_level("INFO", logger="torchrig.fit"):
        fit = SSDSFitter(cfg).fit(src, P, Y)
    assert fit.rig_.num_helpers == 3 and not any("helper_rejected" in h for h in fit.history_)
    assert "27 training poses for the stand-in controller's 27 pose features, 1.00 per feature" in caplog.text
