"""Closed-form similarity estimation (Umeyama / Horn) used to initialise inserted helpers."""

import pytest
import torch

from torchrig.fit.umeyama import similarity_transform
from torchrig.rotations import quat_to_matrix, random_quat

pytestmark = pytest.mark.numeric  # rerun under MKL_CBWR=COMPATIBLE by .ci/run

D = torch.float64


def _known(batch, n, seed=0):
    g = torch.Generator().manual_seed(seed)
    src = torch.randn(*batch, n, 3, generator=g, dtype=D)
    R = quat_to_matrix(random_quat(*batch, generator=g, dtype=D))
    s = 0.5 + 2.0 * torch.rand(batch, generator=g, dtype=D)
    t = torch.randn(*batch, 3, generator=g, dtype=D)
    dst = s[..., None, None] * (src @ R.transpose(-1, -2)) + t[..., None, :]
    return src, dst, s, R, t


def test_recovers_known_similarity_exactly_batched():
    src, dst, s, R, t = _known((2, 3), 10)
    s2, R2, t2 = similarity_transform(src, dst)
    assert s2.shape == (2, 3) and R2.shape == (2, 3, 3, 3) and t2.shape == (2, 3, 3)
    torch.testing.assert_close(s2, s, atol=1e-10, rtol=0)
    torch.testing.assert_close(R2, R, atol=1e-10, rtol=0)
    torch.testing.assert_close(t2, t, atol=1e-10, rtol=0)
    assert torch.allclose(torch.linalg.det(R2), torch.ones(2, 3, dtype=D))


def test_weights_ignore_outliers_and_equal_duplicated_points():
    src, dst, s, R, t = _known((4,), 12, seed=1)
    g = torch.Generator().manual_seed(2)
    dst_bad = dst.clone()
    dst_bad[:, :3] += 5.0 * torch.randn(4, 3, 3, generator=g, dtype=D)  # three outliers
    w = torch.ones(4, 12, dtype=D)
    w[:, :3] = 0.0
    s2, R2, t2 = similarity_transform(src, dst_bad, w)
    torch.testing.assert_close(s2, s, atol=1e-10, rtol=0)
    torch.testing.assert_close(R2, R, atol=1e-10, rtol=0)
    torch.testing.assert_close(t2, t, atol=1e-10, rtol=0)
    # integer weights are point multiplicities (on noisy data, where weighting matters)
    noisy = dst + 0.1 * torch.randn(dst.shape, generator=g, dtype=D)
    wi = torch.randint(1, 4, (12,), generator=g).to(D)
    rep = wi.long()
    a = similarity_transform(src, noisy, wi.expand(4, 12))
    b = similarity_transform(src.repeat_interleave(rep, dim=1), noisy.repeat_interleave(rep, dim=1))
    for x, y in zip(a, b, strict=True):
        torch.testing.assert_close(x, y, atol=1e-10, rtol=0)
    unweighted = similarity_transform(src, noisy)
    assert not torch.allclose(unweighted[2], a[2], atol=1e-6)


def test_rigid_fit_keeps_unit_scale_and_no_reflection():
    src, dst, s, R, t = _known((3,), 8, seed=3)
    s2, R2, t2 = similarity_transform(src, dst, with_scale=False)
    assert torch.equal(s2, torch.ones(3, dtype=D))
    torch.testing.assert_close(R2, R, atol=1e-10, rtol=0)  # the rotation is scale-independent
    # rigid translation: t = mu_d - R mu_s
    torch.testing.assert_close(t2, dst.mean(1) - (R2 @ src.mean(1)[..., None])[..., 0], atol=1e-10, rtol=0)
    # a mirrored target: the best proper rotation, never a reflection
    mirrored = src * torch.tensor([-1.0, 1.0, 1.0], dtype=D)
    _, Rm, _ = similarity_transform(src, mirrored)
    assert torch.allclose(torch.linalg.det(Rm), torch.ones(3, dtype=D))


def test_shape_errors_name_the_shapes():
    with pytest.raises(ValueError, match=r"\(\.\.\., N, 3\)"):
        similarity_transform(torch.zeros(5, 2), torch.zeros(5, 2))
    with pytest.raises(ValueError, match="same N"):
        similarity_transform(torch.zeros(5, 3), torch.zeros(4, 3))
    with pytest.raises(ValueError, match="non-negative"):
        similarity_transform(torch.zeros(5, 3), torch.zeros(5, 3), -torch.ones(5))
