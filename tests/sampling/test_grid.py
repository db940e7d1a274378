"""torchrig.sampling.grid: the pieces of the SO(3) grid and of the limit map against closed forms.

(Regularity, Haar uniformity, stratification and in-limit uniformity are in tests/sampling/test_selection.py.)
"""

import math

import pytest
import torch

from torchrig.rotations import quat_conjugate, quat_multiply, quat_rotate, swing_twist
from torchrig.sampling.grid import (
    _healpix_nest_z_phi,
    _hopf_quat,
    _Limits,
    halton,
    kronecker,
    per_joint_samples,
    random_poses,
    sample_joint_rotations,
    so3_grid,
    stratified_poses,
)
from torchrig.skeleton import JointLimits, Skeleton

D = torch.float64


def _skeleton(axis=(1.0, 0.0, 0.0), swing=0.6, tmin=-0.3, tmax=0.5, J=2):
    a = torch.tensor([axis] * J, dtype=D)
    lim = JointLimits(a / a.norm(dim=1, keepdim=True), torch.full((J,), swing, dtype=D),
                      torch.full((J,), tmin, dtype=D), torch.full((J,), tmax, dtype=D))  # fmt: skip
    t = torch.zeros(J, 3, dtype=D)
    t[1:, 0] = 1.0
    rest = torch.tensor([[0.0, 0.0, 0.0, 1.0]] * J, dtype=D)
    return Skeleton([f"j{i}" for i in range(J)], [-1] + list(range(J - 1)), t, rest, limits=lim)


def test_healpix_base_pixels_have_the_closed_form_centres():
    f = torch.arange(12)
    zero = torch.zeros(12, dtype=torch.long)
    z, phi = _healpix_nest_z_phi(f, zero, zero, 1)
    torch.testing.assert_close(z, torch.tensor([2 / 3] * 4 + [0.0] * 4 + [-2 / 3] * 4, dtype=D))
    quarter = torch.arange(4, dtype=D) * math.pi / 2
    torch.testing.assert_close(phi, torch.cat([quarter + math.pi / 4, quarter, quarter + math.pi / 4]))


@pytest.mark.parametrize("nside", [2, 4])
def test_healpix_pixels_are_distinct_and_on_4_nside_minus_1_rings(nside):
    face = torch.arange(12).repeat_interleave(nside * nside)
    ix = torch.arange(nside).repeat_interleave(nside).repeat(12)
    iy = torch.arange(nside).repeat(12 * nside)
    z, phi = _healpix_nest_z_phi(face, ix, iy, nside)
    pts = torch.stack([torch.sqrt(1 - z**2) * torch.cos(phi), torch.sqrt(1 - z**2) * torch.sin(phi), z], 1)
    d = torch.cdist(pts, pts) + 10 * torch.eye(len(z), dtype=D)
    assert float(d.min()) > 0.3 / nside  # 12 nside^2 distinct centres
    rings = torch.unique(torch.round(z * 1e9))
    assert rings.numel() == 4 * nside - 1
    assert abs(float(z.mean())) < 1e-12  # north and south mirror each other
    assert bool(((phi >= 0) & (phi < 2 * math.pi)).all())


def test_hopf_quaternions_fibre_over_the_sphere():
    """conj(q) e_x depends on (theta, phi) only: the point (cos t, -sin t sin phi, sin t cos phi) of S^2."""
    z = torch.tensor([0.3, -0.7, 0.95, 0.0], dtype=D)
    phi = torch.tensor([1.1, 4.0, 0.2, 2.5], dtype=D)
    s = torch.sqrt(1 - z**2)
    expected = torch.stack([z, -s * torch.sin(phi), s * torch.cos(phi)], 1)
    ex = torch.tensor([1.0, 0.0, 0.0], dtype=D)
    for psi in (0.1, 2.0, 5.5):
        q = _hopf_quat(z, phi, torch.full_like(z, psi))
        assert bool((q[:, 3] >= 0).all())
        torch.testing.assert_close(q.norm(dim=1), torch.ones(4, dtype=D))
        torch.testing.assert_close(quat_rotate(quat_conjugate(q), ex.expand(4, 3)), expected)


def test_the_first_level_of_the_grid_covers_every_base_cell_once():
    q = so3_grid(72)
    d = 2 * torch.acos((q @ q.T).abs().clamp(max=1)) + 10 * torch.eye(72, dtype=D)
    assert float(d.min()) > 0.5  # 72 distinct, well separated rotations
    level1 = so3_grid(72 + 576)[72:]  # each level-1 point's nearest level-0 point: 8 children per cell
    parent = (2 * torch.acos((level1 @ q.T).abs().clamp(max=1))).argmin(1)
    assert torch.bincount(parent, minlength=72).tolist() == [8] * 72


def test_kronecker_uses_the_generalised_golden_ratios():
    golden = (1 + math.sqrt(5)) / 2
    k1 = kronecker(3, 1, shift=torch.zeros(1, dtype=D))
    torch.testing.assert_close(k1[:, 0], torch.tensor([(n / golden) % 1 for n in (1, 2, 3)], dtype=D))
    plastic = 1.324717957244746  # x^3 = x + 1
    k2 = kronecker(2, 2, shift=torch.zeros(2, dtype=D))
    torch.testing.assert_close(k2[0], torch.tensor([1 / plastic, 1 / plastic**2], dtype=D))
    torch.testing.assert_close(kronecker(1, 2)[0], torch.remainder(0.5 + k2[0], 1.0))  # default shift 1/2


def test_halton_radical_inverses_shifts_and_errors():
    h = halton(6, 2)
    torch.testing.assert_close(h[:, 1], torch.tensor([1 / 3, 2 / 3, 1 / 9, 4 / 9, 7 / 9, 2 / 9], dtype=D))
    s = torch.tensor([0.75, 0.5], dtype=D)
    torch.testing.assert_close(halton(6, 2, shift=s), torch.remainder(h + s, 1.0))
    assert halton(0, 3).shape == (0, 3)
    with pytest.raises(ValueError, match="dim must be <= 12"):
        halton(3, 13)
    with pytest.raises(ValueError, match="need n >= 0, dim >= 1, start >= 0; got n=-1"):
        halton(-1)
    with pytest.raises(ValueError, match="got n=2, dim=0"):
        kronecker(2, 0)
    with pytest.raises(ValueError, match=r"halton: shift must have shape \(3,\)"):
        halton(2, 3, shift=torch.zeros(2))


def test_the_limit_frame_is_orthonormal_and_the_cube_centre_is_a_pure_twist():
    sk = _skeleton(axis=(0.3, -1.0, 0.4))
    lim = _Limits.of(sk)
    frame = torch.stack([lim.e1, lim.e2, lim.axis], 1)  # (J, 3, 3)
    torch.testing.assert_close(frame @ frame.transpose(1, 2), torch.eye(3, dtype=D).expand(2, 3, 3))
    torch.testing.assert_close(torch.linalg.det(frame), torch.ones(2, dtype=D))
    u = torch.tensor([[[0.5, 0.5, t]] for t in (0.0, 0.25, 1.0)], dtype=D)  # (3, 1, 3): disk centre
    r = lim.relative(u, torch.tensor([0]))
    swing, twist = swing_twist(r, lim.axis[0])
    torch.testing.assert_close(swing, torch.zeros_like(swing), atol=1e-7, rtol=0)
    torch.testing.assert_close(twist[:, 0], torch.tensor([-0.3, -0.1, 0.5], dtype=D))
    rim = lim.relative(torch.tensor([[[1.0, 0.5, lim.zero_twist_unit(0)]]], dtype=D), torch.tensor([0]))
    swing, twist = swing_twist(rim, lim.axis[0])  # the disk's edge: the cone's rim, without twist
    assert float(swing) == pytest.approx(0.6, abs=1e-12) and float(twist) == pytest.approx(0.0, abs=1e-12)


def test_the_concentric_and_lambert_maps_preserve_area():
    """A point's max-norm square radius rho in [-1, 1]^2 becomes its cap-area fraction: (1 - cos a)/(1 - cos c) = rho^2.

    The square of max-norm radius rho holds the area fraction rho^2, so the map is area-preserving onto the cap.
    """
    sk = _skeleton(swing=1.0, J=1)
    lim = _Limits.of(sk)
    g = torch.Generator().manual_seed(0)
    u = torch.rand(500, 1, 3, generator=g, dtype=D)
    swing, twist = swing_twist(lim.relative(u, torch.tensor([0])), lim.axis[0])
    frac = (1 - torch.cos(swing[:, 0])) / (1 - math.cos(1.0))
    rho = torch.maximum((2 * u[:, 0, 0] - 1).abs(), (2 * u[:, 0, 1] - 1).abs())
    torch.testing.assert_close(frac, rho**2, atol=1e-10, rtol=0)
    torch.testing.assert_close(twist[:, 0], -0.3 + 0.8 * u[:, 0, 2], atol=1e-10, rtol=0)


def test_bad_limits_are_refused_with_the_joint():
    sk = _skeleton()
    sk.limits.twist_axis[1] = 0.0
    with pytest.raises(ValueError, match=r"zero axis for joints \[1\]"):
        _Limits.of(sk)
    sk = _skeleton()
    sk.limits.swing = sk.limits.swing[:1]
    with pytest.raises(ValueError, match=r"limits.swing: expected 2 joints, got shape \(1,\)"):
        _Limits.of(sk)


@pytest.mark.parametrize("n", [1, 3])
def test_a_twist_max_of_the_wrong_length_is_refused_like_the_other_limits(n):
    sk = _skeleton()
    sk.limits.twist_max = torch.full((n,), 0.5, dtype=D)
    with pytest.raises(ValueError, match=rf"limits.twist_max: expected 2 joints, got shape \({n},\)"):
        sample_joint_rotations(sk, 1, 2)


def test_samplers_refuse_negative_counts_and_accept_a_generator():
    sk = _skeleton()
    for f in (lambda: sample_joint_rotations(sk, 0, -1), lambda: random_poses(sk, -1, 0),
              lambda: stratified_poses(sk, -2, 0)):  # fmt: skip
        with pytest.raises(ValueError, match="n must be >= 0"):
            f()
    a = stratified_poses(sk, 5, torch.Generator().manual_seed(3))
    assert torch.equal(a, stratified_poses(sk, 5, 3))
    assert random_poses(sk, 0, 0).shape == (0, 2, 4)
    poses, ids = per_joint_samples(sk, 4, joints=[])
    assert poses.shape == (0, 2, 4) and ids.shape == (0,)


def test_start_and_shift_select_the_sequence():
    sk = _skeleton()
    full = sample_joint_rotations(sk, 1, 10)
    torch.testing.assert_close(sample_joint_rotations(sk, 1, 4, start=6), full[6:])
    s = torch.tensor([0.1, 0.2, 0.3], dtype=D)
    shifted = sample_joint_rotations(sk, 1, 10, shift=s)
    assert not torch.allclose(shifted, full)
    rel = quat_multiply(quat_conjugate(sk.rest_rotations[1]), shifted)
    assert bool(sk.limits.contains(torch.stack([rel, rel], 1))[:, 1].all())
