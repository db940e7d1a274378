"""A helper that does not lower the held-back error is taken out and another region tried (``fit.replace_min_gain``).

At a fixed helper budget the fit inserts ``H`` helpers whatever each one buys; on CesiumMan DQS four of eight gained
under 0.5 % of the held-back RMSE through the stand-in controller and one lost 0.1 % (docs/benchmarks.md). With
``fit.replace_min_gain`` set, every helper must pay: when the fit has converged with a new helper, its relative
held-back gain (:func:`torchrig.fit.heldback.helper_gain`, measured by :func:`torchrig.fit.heldback.heldback_rmse`)
is compared with ``replace_min_gain``; below it, the fit returns to its state just before that insertion
(:mod:`torchrig.fit.snapshot`) and inserts again with the rejected helper's parent joint excluded for the rest of the
fit (no candidate region is seeded on a vertex that depends mostly on it, or parented to it). After
``replace_retries`` rejections in a row the fit stops with the helpers that paid and says why
(``stop: "helper_gain"``). Only a fit whose stand-in has at
least ``fit.replace_min_poses_per_feature`` training poses per pose feature replaces helpers: with fewer the stand-in's
measure is noise.
"""

from __future__ import annotations

import logging

from torchrig.fit.snapshot import copy_tree, restore_snapshot, take_snapshot

__all__ = ["HelperReplacement"]

log = logging.getLogger("torchrig.fit")


class HelperReplacement:
    """The decision of ``fit.replace_min_gain`` inside :class:`torchrig.fit.ssds.SSDSFitter` (module docstring).

    Attributes:
        min_gain: the relative held-back gain a helper must reach (``fit.replace_min_gain``).
        retries: rejections in a row after which the fit stops (``fit.replace_retries``).
        excluded: parent joints of every helper rejected so far (no later helper goes there: the same region kept
            seeding helpers that did not pay, on the quadruped DQS the tail three times in one fit).
        rejected: rejections in a row so far.
        total: rejections over the whole fit (each adds ``max_rounds_per_helper`` rounds to the round budget).
        snapshot: the fit just before the latest insertion (:func:`torchrig.fit.snapshot.take_snapshot`), with the
            held-back RMSE then (``heldback_prev``) and the index of the history entry of that insertion.
    """

    def __init__(self, min_gain: float, retries: int) -> None:
        self.min_gain, self.retries = float(min_gain), int(retries)
        self.excluded: list[int] = []
        self.rejected = 0
        self.total = 0
        self.snapshot: dict | None = None

    def before_insert(self, fitter, info: dict) -> None:
        """Keep the fit as it is before the insertion that this round's ``info`` will record."""
        self.snapshot = take_snapshot(fitter, info)
        self.snapshot["heldback_prev"] = fitter._heldback_prev
        self.snapshot["history_index"] = len(fitter.history_)  # this round's entry, appended after the decision

    def check(self, fitter, info: dict) -> str:
        """After the converged fit's held-back measure (``info["heldback_gain"]``): ``"keep"`` the new helper,
        ``"retry"`` (the fit was put back to before it; insert again) or ``"stop"`` (put back; no more helpers)."""
        gain = info.get("heldback_gain")
        if gain is None or self.snapshot is None:
            return "keep"
        if gain >= self.min_gain:
            self.rejected = 0
            return "keep"
        parent = int(fitter._helpers.parents[-1])
        helpers = int(info["helpers"])
        restore_snapshot(fitter, self.snapshot, info)
        fitter._heldback_prev = self.snapshot["heldback_prev"]
        fitter.history_[self.snapshot["history_index"]]["rejected"] = True
        del info["heldback_gain"]  # it was the rejected helper's; the restored count's gain is on its own entry
        info["helper_rejected"] = {"parent": parent, "heldback_gain": float(gain), "helpers": helpers}
        self.excluded.append(parent)
        self.rejected += 1
        self.total += 1
        self.snapshot = None
        name = fitter._d.skeleton.names[parent]
        if self.rejected > self.retries:
            log.info(
                "SSDS fit: helper %d (under %s) gained %.4f < fit.replace_min_gain=%g on the held-back poses, %d "
                "helpers rejected in a row (fit.replace_retries=%d); the fit stops with %d helpers",
                helpers, name, gain, self.min_gain, self.rejected, self.retries, int(info["helpers"]),
            )  # fmt: skip
            return "stop"
        log.info(
            "SSDS fit: helper %d (under %s) gained %.4f < fit.replace_min_gain=%g on the held-back poses; removed, "
            "inserting another away from %s",
            helpers, name, gain, self.min_gain, ", ".join(fitter._d.skeleton.names[j] for j in self.excluded),
        )  # fmt: skip
        return "retry"

    def state(self) -> dict:
        """Plain dict (CPU tensors) for the fitter's ``state_dict``."""
        snapshot = copy_tree(self.snapshot, "cpu")
        return {"excluded": list(self.excluded), "rejected": self.rejected, "total": self.total, "snapshot": snapshot}

    def load(self, d: dict | None) -> None:
        """Restore :meth:`state` (None: nothing decided yet)."""
        d = d or {}
        self.excluded = [int(j) for j in d.get("excluded", [])]
        self.rejected = int(d.get("rejected", 0))
        self.total = int(d.get("total", 0))
        self.snapshot = copy_tree(d.get("snapshot"))
