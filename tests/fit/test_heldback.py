"""``fit.max_helpers: auto``: the held-back measure (torchrig.fit.heldback) and the fit's decision."""

import pytest
import torch
from demo_case import demo_case, resumed_fit

from torchrig.config import load_config
from torchrig.configtools import ConfigError
from torchrig.fit import SSDSConfig, SSDSFitter
from torchrig.fit.heldback import heldback_rmse, heldback_split, helper_gain
from torchrig.fit.summary import fit_summary

D = torch.float64


pytestmark = [pytest.mark.usefixtures("one_thread"), pytest.mark.numeric]  # numeric: rerun under MKL_CBWR


def _case(name="psd_arm", Q=50, angle=0.9, seed=0):
    return demo_case(name, Q, angle, seed, dtype=D)


def _auto(**kw):
    return SSDSConfig(**{"dtype": "float64", "max_helpers": "auto", "max_rounds_per_helper": 4, **kw})


def _kept_and_rejected(fitter):
    """The held-back measurements of the history: [(helpers, heldback %, gain or None)]."""
    hist = fitter.history_
    return [(h["helpers"], h["heldback_rmse_pct"], h.get("heldback_gain")) for h in hist if "heldback_rmse_pct" in h]


def test_heldback_split_holds_back_every_tenth_pose():
    held = heldback_split(35)
    assert held.tolist() == [q % 10 == 9 for q in range(35)]
    assert heldback_split(3).tolist() == [False, False, True]
    assert heldback_split(1).tolist() == [True]
    with pytest.raises(ValueError, match="every >= 2"):
        heldback_split(10, every=1)
    assert helper_gain(2.0, 1.5) == pytest.approx(0.25) and helper_gain(0.0, 0.0) == 0.0


def test_heldback_rmse_without_helpers_is_the_lbs_error_and_rest_helpers_change_nothing():
    src, P, Y = _case("psd_arm", Q=80)
    fit = SSDSFitter(SSDSConfig(dtype="float64", max_helpers=2, max_rounds=8, max_rounds_per_helper=4)).fit(src, P, Y)
    d, hb = fit._d, fit._helpers
    idx, w = fit._current_weights()
    held = heldback_split(d.Q)
    targets = d.Y.reshape(d.V, d.Q, 3).transpose(0, 1)
    e = heldback_rmse(d, hb, idx, w, held)
    # helpers held at their rest TRS in every pose: the regression predicts rest exactly (targets 0)
    with torch.no_grad():
        hb.translation.copy_(hb.rest_translation.expand_as(hb.translation))
        hb.rotation.copy_(hb.rest_rotation.expand_as(hb.rotation))
        hb.log_scale.copy_(hb.rest_scale.log().expand_as(hb.log_scale))
    rest = heldback_rmse(d, hb, idx, w, held)
    bones = torch.cat([d.M, hb.skin_transforms(d.G, d.ibm, d.mesh_inv)], 1)[held]
    from torchrig.skinning import lbs

    direct = float(((lbs(d.v, bones.detach(), idx, w) - targets[held]) ** 2).sum(-1).mean().sqrt())
    assert rest == pytest.approx(direct, rel=1e-9)
    assert e < rest  # the fitted, controller-predicted helpers beat helpers frozen at rest


def test_auto_gives_a_plain_lbs_source_no_helper():
    src, P, Y = _case("branched", Q=40)
    fit = SSDSFitter(_auto(auto_max_helpers=3)).fit(src, P, Y)
    assert fit.rig_.num_helpers == 0 and fit.stop_reason_ == "helper_gain"
    last = fit.history_[-1]
    # two helpers in a row (AutoHelperBudget.patience) gained nothing on the held-back poses: both given back
    assert last["auto_rejected"] == 2 and last["helpers"] == 0 and last["heldback_gain"] < 0.01
    assert fit.helper_translation_.shape == (40, 0, 3)
    # the result is the state before the rejected helper: LBS recovered (the quadratic form's float floor)
    rmse = float(((fit.reconstruct() - Y) ** 2).sum(-1).mean().sqrt())
    assert rmse < 1e-6 * src.bbox_diagonal() and last["rmse"] < 1e-6 * src.bbox_diagonal()


def test_auto_keeps_inserting_while_the_heldback_gain_passes_the_threshold():
    src, P, Y = _case("psd_arm", Q=50)
    fit = SSDSFitter(_auto(auto_max_helpers=6, auto_min_gain=0.05)).fit(src, P, Y)
    m = _kept_and_rejected(fit)
    H = fit.rig_.num_helpers
    assert H >= 2  # five pose-space correctives need several helpers
    # every measured count up to the result gained at least the threshold per helper
    upto = [(h, e, g) for h, e, g in m if h <= H and g is not None]
    assert upto and all(g >= 0.05 for _, _, g in upto[:H])
    errors = [e for h, e, g in m if h <= H and (g is None or g >= 0.05)]
    assert errors == sorted(errors, reverse=True)
    last = fit.history_[-1]
    if fit.stop_reason_ == "helper_gain":  # the helpers after H did not pay: given back, the state of H helpers
        assert last["heldback_gain"] < 0.05 and last["helpers"] == H and last["auto_rejected"] >= 1
        rmse = float(((fit.reconstruct() - Y) ** 2).sum(-1).mean().sqrt())
        assert rmse == pytest.approx(last["rmse"], rel=1e-5)
    else:
        assert fit.stop_reason_ == "helper_budget" and H == 6
    assert last["helper_budget"] == 6
    # a stricter threshold never keeps more helpers
    strict = SSDSFitter(_auto(auto_max_helpers=6, auto_min_gain=0.5)).fit(src, P, Y)
    assert strict.rig_.num_helpers < H


def test_a_numeric_max_helpers_inserts_exactly_that_many_and_measures_each_count():
    src, P, Y = _case("psd_arm", Q=30)
    fit = SSDSFitter(SSDSConfig(dtype="float64", max_helpers=2, max_rounds_per_helper=3)).fit(src, P, Y)
    assert fit.rig_.num_helpers == 2 and fit.stop_reason_ == "helper_budget"
    measured = [
        (h["helpers"], h["heldback_rmse_pct"], h.get("heldback_gain")) for h in fit.history_ if "heldback_rmse_pct" in h
    ]
    assert [m[0] for m in measured] == [0, 1, 2] and measured[0][2] is None
    for (_, before, _), (_, after, gain) in zip(measured, measured[1:], strict=False):
        assert gain == pytest.approx((before - after) / before, rel=1e-12)  # each helper's own gain
    assert fit.history_[-1]["helper_budget"] == 2 and "stop_detail" not in fit.history_[-1]
    # the fit's report: each helper's parent, region and held-back gain; the fit -> controller loss
    summary = fit_summary(fit, Y, float(src.bbox_diagonal()), controller_train_rmse_pct=1.0)
    assert [h["parent"] for h in summary["helpers"]] == [src.skeleton.names[p] for p in fit.rig_.helper_parents]
    assert summary["heldback_rmse_pct"] == [m[1] for m in measured]
    assert [h["heldback_gain"] for h in summary["helpers"]] == pytest.approx([m[2] for m in measured[1:]])
    assert all(h["region_size"] >= SSDSConfig().region_vertices for h in summary["helpers"])
    direct = 100.0 * float(((fit.reconstruct() - Y) ** 2).sum(-1).mean().sqrt()) / float(src.bbox_diagonal())
    assert summary["per_pose_train_rmse_pct"] == pytest.approx(direct, rel=1e-9)
    assert summary["controller_loss_ratio"] == pytest.approx(1.0 / direct, rel=1e-9)


def test_a_short_round_budget_is_said_in_the_history():
    src, P, Y = _case("psd_arm", Q=30)
    fit = SSDSFitter(SSDSConfig(dtype="float64", max_helpers=3, max_rounds=5, max_rounds_per_helper=2, tol=0.0))
    fit.fit(src, P, Y)
    last = fit.history_[-1]
    assert last["stop"] == "max_rounds" and fit.rig_.num_helpers == 2
    assert "ended the fit with 2 of fit.max_helpers=3 helpers" in last["stop_detail"]
    auto = SSDSFitter(_auto(max_rounds=3, max_rounds_per_helper=2, tol=0.0, auto_min_gain=0.0)).fit(src, P, Y)
    assert "of fit.max_helpers=auto (at most 16) helpers" in auto.history_[-1]["stop_detail"]


def test_auto_resumes_to_the_uninterrupted_result():
    src, P, Y = _case("psd_arm", Q=30)
    cfg = _auto(auto_max_helpers=3, auto_min_gain=0.05)
    full = SSDSFitter(cfg).fit(src, P, Y)
    stop = next(i for i, h in enumerate(full.history_) if h.get("heldback_gain") is not None) + 1
    resumed = resumed_fit(cfg, stop, src, P, Y)
    assert [h["loss"] for h in resumed.history_] == [h["loss"] for h in full.history_]
    assert resumed.rig_.num_helpers == full.rig_.num_helpers
    assert torch.equal(resumed.rig_.weight_values, full.rig_.weight_values)


def test_auto_settings_are_validated_and_read_from_a_config(tmp_path):
    for kw, field in [({"max_helpers": "many"}, "max_helpers"), ({"auto_min_gain": 1.5}, "auto_min_gain"),
                      ({"auto_max_helpers": 0}, "auto_max_helpers")]:  # fmt: skip
        with pytest.raises(ConfigError, match=f"SSDSConfig.{field}"):
            SSDSConfig(**kw).validate()
    assert SSDSConfig(max_helpers="auto").helper_budget() == 16 and SSDSConfig(max_helpers=3).helper_budget() == 3
    path = tmp_path / "c.yaml"
    path.write_text("fit:\n  max_helpers: auto\n")
    cfg = load_config(path, ["fit.auto_min_gain=0.05"])
    assert cfg.fit.max_helpers == "auto" and cfg.fit.auto_min_gain == 0.05
    with pytest.raises(ConfigError, match="max_helpers"):
        load_config(path, ["fit.max_helpers=lots"])


def test_ridge_loo_recovers_a_linear_map_and_shrinks_noise_to_the_mean():
    from torchrig.fit.heldback import ridge_loo

    g = torch.Generator().manual_seed(0)
    X = torch.randn(200, 10, generator=g, dtype=D)
    b = torch.randn(10, 2, generator=g, dtype=D)
    Y = torch.cat([X @ b + 3.0 + 0.01 * torch.randn(200, 2, generator=g, dtype=D),
                   torch.randn(200, 1, generator=g, dtype=D)], 1)  # fmt: skip
    Xn = torch.randn(50, 10, generator=g, dtype=D)
    pred = ridge_loo(X, Y, Xn)
    torch.testing.assert_close(pred[:, :2], Xn @ b + 3.0, atol=0.02, rtol=0)
    assert float((pred[:, 2] - Y[:, 2].mean()).abs().max()) < 0.3  # pure noise: strongly shrunk
