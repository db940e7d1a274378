"""Helper bones: non-rigid (scale + rotation + translation) bones local to a parent joint.

A helper ``h`` is a child of skeleton joint ``p(h)`` with a rest local TRS ``R0_h`` (translation
``t0``, rotation ``q0``, scale ``s0``). In pose ``q`` its local transform is
``L_qh = T(t_qh) R(q_qh) S(s_qh)`` and its global ``G_qh = G_{q,p(h)} L_qh``. Its inverse bind
matrix is ``IBM_h = inv(R0_h) IBM_{p(h)}``, so a helper at its rest TRS skins exactly like its
parent joint, and the glTF skinning formula ``inv(mesh) G_qh IBM_h`` holds for helpers as for joints.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from torchrig.errors import InputError
from torchrig.rotations import quat_identity, quat_normalize, trs_to_matrix
from torchrig.skinning import skinning_transforms

__all__ = ["helper_inverse_bind", "helper_globals", "helper_local_transforms", "HelperBones"]


def helper_local_transforms(translation: Tensor, rotation: Tensor, scale: Tensor) -> Tensor:
    """Local ``T @ R @ S`` of helpers: ``(..., H, 3)``, ``(..., H, 4)``, ``(..., H, 3)`` -> ``(..., H, 4, 4)``."""
    return trs_to_matrix(translation, rotation, scale)


def helper_inverse_bind(joint_inverse_bind: Tensor, parents: Tensor, rest_local: Tensor) -> Tensor:
    """``IBM_h = inv(R0_h) @ IBM_{p(h)}``: ``(H, 4, 4)`` from ``(J, 4, 4)``, ``(H,)``, ``(H, 4, 4)``."""
    if rest_local.shape != (parents.shape[0], 4, 4):
        raise InputError(
            f"helper_inverse_bind: rest_local must have shape ({parents.shape[0]}, 4, 4), got {tuple(rest_local.shape)}"
        )
    return torch.linalg.inv(rest_local) @ joint_inverse_bind[parents]


def helper_globals(joint_globals: Tensor, parents: Tensor, local: Tensor) -> Tensor:
    """``G_qh = G_{q,p(h)} @ L_qh``: ``(..., H, 4, 4)`` from ``(..., J, 4, 4)``, ``(H,)``, ``(..., H, 4, 4)``."""
    if local.shape[-3] != parents.shape[0]:
        raise InputError(f"helper_globals: {parents.shape[0]} parents but local has shape {tuple(local.shape)}")
    return joint_globals[..., parents, :, :] @ local


def _as_rows(x: Tensor | None, rows: int, n: int, default: Tensor, name: str) -> Tensor:
    """``x`` broadcast to ``(rows, n)`` (or ``default`` when None), with a clear shape error."""
    if x is None:
        return default.expand(rows, n).clone()
    x = torch.as_tensor(x, dtype=default.dtype, device=default.device)
    if x.dim() == 1:
        x = x.expand(rows, n)
    if tuple(x.shape) != (rows, n):
        raise InputError(f"HelperBones.add({name}): expected shape ({rows}, {n}) or ({n},), got {tuple(x.shape)}")
    return x.clone()


class HelperBones(nn.Module):
    """Per-pose local TRS parameters of ``H`` helper bones over ``Q`` training poses.

    Parameters (the per-pose values the SSDS fit optimises):
        ``translation (Q, H, 3)``, ``rotation (Q, H, 4)`` (any norm; normalised in :meth:`local`),
        ``log_scale (Q, H, 3)`` (scale ``exp(log_scale)``, positive by construction).
    Buffers: ``parents (H,)`` parent joints, ``rest_translation (H, 3)``, ``rest_rotation (H, 4)``,
    ``rest_scale (H, 3)`` the rest local TRS ``R0_h`` relative to the parent.

    With ``rigid=True`` the scale is fixed to exactly 1 (``log_scale`` is kept at 0 and never
    requires grad): rigid helper bones as in Mukai's I3D 2015 approach, for comparison with the
    non-rigid (scaled) helpers of SSDS on the same data.

    :meth:`add` appends a helper by re-creating the three Parameters with one more column (the
    existing helpers' values are kept). Optimisers hold references to the old tensors, so create
    the optimiser *after* ``add`` — the SSDS fitter builds a fresh optimiser every block step.

    Args:
        num_poses: ``Q``.
        rigid: fix the scale to 1.
        dtype, device: of every tensor.
    """

    def __init__(
        self,
        num_poses: int,
        rigid: bool = False,
        dtype: torch.dtype = torch.float32,
        device: torch.device | str | None = None,
    ) -> None:
        super().__init__()
        Q = int(num_poses)
        if Q < 1:
            raise InputError(f"HelperBones: num_poses must be >= 1, got {num_poses}")
        self.rigid = bool(rigid)
        kw = {"dtype": dtype, "device": device}
        self.register_buffer("parents", torch.zeros(0, dtype=torch.long, device=device))
        self.register_buffer("rest_translation", torch.zeros(0, 3, **kw))
        self.register_buffer("rest_rotation", torch.zeros(0, 4, **kw))
        self.register_buffer("rest_scale", torch.zeros(0, 3, **kw))
        self.translation = nn.Parameter(torch.zeros(Q, 0, 3, **kw))
        self.rotation = nn.Parameter(torch.zeros(Q, 0, 4, **kw))
        self.log_scale = nn.Parameter(torch.zeros(Q, 0, 3, **kw), requires_grad=not self.rigid)

    @property
    def num_helpers(self) -> int:
        return int(self.parents.shape[0])

    @property
    def num_poses(self) -> int:
        return int(self.translation.shape[0])

    def local(self) -> tuple[Tensor, Tensor, Tensor]:
        """Per-pose local TRS ``(t (Q, H, 3), q (Q, H, 4) unit, s (Q, H, 3) positive)``."""
        s = torch.ones_like(self.log_scale) if self.rigid else torch.exp(self.log_scale)
        return self.translation, quat_normalize(self.rotation), s

    def rest_local(self) -> Tensor:
        """Rest local matrices ``R0_h``: ``(H, 4, 4)``."""
        return trs_to_matrix(self.rest_translation, self.rest_rotation, self.rest_scale)

    def inverse_bind(self, joint_inverse_bind: Tensor) -> Tensor:
        """Helper inverse bind matrices ``inv(R0_h) IBM_p(h)``: ``(H, 4, 4)`` from ``(J, 4, 4)``."""
        return helper_inverse_bind(joint_inverse_bind, self.parents, self.rest_local())

    def skin_transforms(
        self, joint_globals: Tensor, joint_inverse_bind: Tensor, mesh_inverse: Tensor | None = None
    ) -> Tensor:
        """Helper skinning matrices ``inv(mesh) G_{q,p(h)} L_qh IBM_h``: ``(Q, H, 4, 4)``.

        Args:
            joint_globals: ``(Q, J, 4, 4)`` joint global transforms of the ``Q`` poses.
            joint_inverse_bind: ``(J, 4, 4)``.
            mesh_inverse: ``(4, 4)`` inverse global of the skinned mesh node (identity if None).
        """
        Q, H = self.num_poses, self.num_helpers
        if joint_globals.dim() != 4 or joint_globals.shape[0] != Q or joint_globals.shape[-2:] != (4, 4):
            raise InputError(
                f"HelperBones.skin_transforms: joint_globals must be ({Q}, J, 4, 4), got {tuple(joint_globals.shape)}"
            )
        t, q, s = self.local()
        hg = helper_globals(joint_globals, self.parents, helper_local_transforms(t, q, s))
        if H == 0:
            return hg
        return skinning_transforms(hg, self.inverse_bind(joint_inverse_bind), mesh_inverse)

    @torch.no_grad()
    def add(
        self,
        parent: int,
        rest_translation: Tensor,
        init_t: Tensor | None = None,
        init_q: Tensor | None = None,
        init_s: Tensor | None = None,
        rest_rotation: Tensor | None = None,
        rest_scale: Tensor | None = None,
    ) -> int:
        """Append a helper; returns its index ``h``. Existing helpers keep their parameters.

        Args:
            parent: parent joint index.
            rest_translation: ``(3,)`` rest translation relative to the parent.
            init_t, init_q, init_s: initial per-pose local TRS ``(Q, 3)``, ``(Q, 4)``, ``(Q, 3)``
                (or ``(3,)`` / ``(4,)`` for all poses); default: the rest TRS. ``init_s`` is
                ignored (scale 1) when ``rigid``.
            rest_rotation, rest_scale: ``(4,)`` / ``(3,)`` rest rotation and scale (default
                identity and ones).
        """
        Q = self.num_poses
        dt, dev = self.translation.dtype, self.translation.device
        r_t = torch.as_tensor(rest_translation, dtype=dt, device=dev).reshape(-1)
        r_q = quat_identity(dtype=dt, device=dev) if rest_rotation is None else torch.as_tensor(rest_rotation).to(dt)
        r_s = torch.ones(3, dtype=dt, device=dev) if rest_scale is None else torch.as_tensor(rest_scale).to(dt)
        for name, x, n in (("rest_translation", r_t, 3), ("rest_rotation", r_q, 4), ("rest_scale", r_s, 3)):
            if tuple(x.shape) != (n,):
                raise InputError(f"HelperBones.add({name}): expected shape ({n},), got {tuple(x.shape)}")
        if self.rigid:
            r_s = torch.ones(3, dtype=dt, device=dev)
        r_q, r_s = quat_normalize(r_q.to(dev)), r_s.to(dev)
        t = _as_rows(init_t, Q, 3, r_t, "init_t")
        q = _as_rows(init_q, Q, 4, r_q, "init_q")
        s = _as_rows(init_s, Q, 3, r_s, "init_s")
        if bool((s <= 0).any()):
            raise InputError("HelperBones.add(init_s): scales must be positive")
        log_s = torch.zeros_like(s) if self.rigid else torch.log(s)
        self.parents = torch.cat([self.parents, torch.tensor([int(parent)], dtype=torch.long, device=dev)])
        self.rest_translation = torch.cat([self.rest_translation, r_t[None]])
        self.rest_rotation = torch.cat([self.rest_rotation, r_q[None]])
        self.rest_scale = torch.cat([self.rest_scale, r_s[None]])
        self.translation = nn.Parameter(torch.cat([self.translation.detach(), t[:, None]], 1))
        self.rotation = nn.Parameter(torch.cat([self.rotation.detach(), q[:, None]], 1))
        self.log_scale = nn.Parameter(
            torch.cat([self.log_scale.detach(), log_s[:, None]], 1), requires_grad=not self.rigid
        )
        return self.num_helpers - 1

    def state(self) -> dict:
        """Plain dict of tensors and a bool (see :meth:`from_state`)."""
        return {
            "rigid": self.rigid,
            "parents": self.parents.clone(),
            "rest_translation": self.rest_translation.clone(),
            "rest_rotation": self.rest_rotation.clone(),
            "rest_scale": self.rest_scale.clone(),
            "translation": self.translation.detach().clone(),
            "rotation": self.rotation.detach().clone(),
            "log_scale": self.log_scale.detach().clone(),
        }

    @classmethod
    def from_state(cls, d: dict, device: torch.device | str | None = None) -> HelperBones:
        t = d["translation"]
        m = cls(t.shape[0], rigid=bool(d["rigid"]), dtype=t.dtype, device=device)
        m.parents = d["parents"].to(device=device, dtype=torch.long)
        for name in ("rest_translation", "rest_rotation", "rest_scale"):
            setattr(m, name, d[name].to(device=device, dtype=t.dtype))
        m.translation = nn.Parameter(t.to(device).clone())
        m.rotation = nn.Parameter(d["rotation"].to(device=device, dtype=t.dtype).clone())
        m.log_scale = nn.Parameter(d["log_scale"].to(device=device, dtype=t.dtype).clone(), requires_grad=not m.rigid)
        return m
