"""The :class:`DeferralPolicy` every agent returns: g~(s, t) and g(s, t)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from sltd_envs.core.checks import check_index, check_indices
from sltd_envs.core.io import load_npz, save_npz

#: Version of the on-disk layout written by :meth:`DeferralPolicy.save`. Version 2 added
#: the ``permanent`` flag; version-1 files still load (as non-permanent policies). The
#: version was bumped, not merely a key added, because a reader that ignored the flag would
#: silently evaluate a permanent hand-over as a per-step rule.
POLICY_FORMAT_VERSION = 2
#: Every format version :meth:`DeferralPolicy.load` reads.
READABLE_POLICY_VERSIONS = (1, 2)
POLICY_KIND = "sltd.DeferralPolicy"


class DeferralPolicy:
    """A time-indexed deferral rule over discrete states.

    Args:
        probabilities: ``g~(s, t)`` as an array of shape (T, S) in [0, 1]: for SLTD the
            posterior probability that the target is worse than the expert minus the
            cost; other agents store their own deferral score in [0, 1].
        decisions: ``g(s, t)``, boolean (T, S); defaults to ``probabilities > threshold``.
        threshold: tau used to form ``decisions``.
        method: Name of the agent that produced it.
        params: JSON-ready hyper-parameters (cost, threshold, ...), saved with the policy.
        arrays: Extra named float arrays saved with the policy (e.g. value estimates).
        permanent: Whether a deferral hands over *for good*: once ``g(s, t)`` defers, the
            expert acts for the rest of the episode, whatever ``g`` says later (the
            Augmented-MDP baseline). ``False`` (the default) is the per-step rule of SLTD,
            where control returns to the target as soon as ``g`` stops deferring.
            :meth:`defer` stays a per-(s, t) query ("hand over here if not yet handed
            over"); :func:`agents.evaluate` and :func:`agents.exact_value` track the mode.

    Raises:
        ValueError: on shapes that disagree, values outside [0, 1], or NaN.

    Example:
        >>> import numpy as np
        >>> g = DeferralPolicy(np.array([[0.1, 0.9]]), threshold=0.5)
        >>> g.defer(1, t=0), g.defer(0, t=0)
        (True, False)
    """

    def __init__(
        self,
        probabilities: np.ndarray,
        decisions: np.ndarray | None = None,
        *,
        threshold: float = 0.5,
        method: str = "custom",
        params: dict[str, Any] | None = None,
        arrays: dict[str, np.ndarray] | None = None,
        permanent: bool = False,
    ) -> None:
        p = np.asarray(probabilities, dtype=np.float64)
        if p.ndim != 2:
            raise ValueError(f"probabilities must have shape (T, S), got {p.shape}")
        if not np.all(np.isfinite(p)) or np.any(p < 0) or np.any(p > 1):
            raise ValueError("probabilities must be finite and lie in [0, 1]")
        d = p > threshold if decisions is None else np.asarray(decisions)
        if d.shape != p.shape:
            raise ValueError(f"decisions must have shape {p.shape}, got {d.shape}")
        if d.dtype != bool:
            if not np.all(np.isin(d, (0, 1))):
                raise ValueError("decisions must be boolean (or 0/1)")
            d = d.astype(bool)
        self.probabilities = p
        self.decisions = d
        for arr in (self.probabilities, self.decisions):
            arr.setflags(write=False)
        self.threshold = float(threshold)
        self.method = method
        self.params = dict(params or {})
        self.arrays = {k: np.asarray(v, dtype=np.float64) for k, v in (arrays or {}).items()}
        if not isinstance(permanent, (bool, np.bool_)):
            raise TypeError(f"permanent must be a bool, got {type(permanent).__name__}")
        self.permanent = bool(permanent)

    @property
    def horizon(self) -> int:
        """Number of steps T."""
        return self.decisions.shape[0]

    @property
    def n_states(self) -> int:
        """Number of discrete states S."""
        return self.decisions.shape[1]

    def defer(self, obs: Any, t: int) -> bool:
        """Whether to hand step ``t`` in state ``obs`` to the expert.

        For a :attr:`permanent` policy this is whether to hand over *here*, if control
        has not been handed over yet; after a hand-over the expert keeps acting.
        """
        s, t = check_index(obs, t, self.horizon, self.n_states)
        return bool(self.decisions[t, s])

    def defer_batch(self, obs: np.ndarray, t: np.ndarray) -> np.ndarray:
        """Vectorized :meth:`defer` for arrays of states and steps.

        Raises:
            ValueError: for non-integer states or steps, or any outside the policy's range.
        """
        s, tt = check_indices(obs, t, self.horizon, self.n_states)
        return self.decisions[tt, s]

    def save(self, path: str | os.PathLike) -> Path:
        """Write ``.npz`` + JSON metadata (never pickle) and return the path written."""
        arrays = {"probabilities": self.probabilities, "decisions": self.decisions}
        arrays.update({f"extra_{k}": v for k, v in self.arrays.items()})
        return save_npz(path, arrays, self._metadata(), kind=POLICY_KIND, version=POLICY_FORMAT_VERSION)

    def _metadata(self) -> dict[str, Any]:
        """The JSON metadata :meth:`save` writes; subclasses add their own keys."""
        return {"threshold": self.threshold, "method": self.method, "params": self.params, "permanent": self.permanent}

    @classmethod
    def load(cls, path: str | os.PathLike) -> DeferralPolicy:
        """Read a policy written by :meth:`save` (any of :data:`READABLE_POLICY_VERSIONS`).

        Version-1 files predate the ``permanent`` flag and load as per-step rules. A
        subclass's ``load`` also restores what its ``_metadata`` added (``_from_file``).

        Raises:
            ValueError: for a corrupt file, a wrong format version or bad content.
        """
        arrays, meta = load_npz(path, kind=POLICY_KIND, versions=READABLE_POLICY_VERSIONS)
        permanent = meta.get("permanent", False)
        if not isinstance(permanent, bool):
            raise ValueError(f"{path} is corrupt: permanent must be true or false, got {permanent!r}")
        if "probabilities" not in arrays or "decisions" not in arrays:
            raise ValueError(f"{path} is corrupt: missing probabilities or decisions")
        if arrays["decisions"].dtype != bool:
            raise ValueError(f"{path} is corrupt: decisions must be boolean")
        extras = {k[len("extra_") :]: v for k, v in arrays.items() if k.startswith("extra_")}
        return cls._from_file(
            path,
            meta,
            arrays["probabilities"],
            arrays["decisions"],
            threshold=meta.get("threshold", 0.5),
            method=meta.get("method", "custom"),
            params=meta.get("params", {}),
            arrays=extras,
            permanent=permanent,
        )

    @classmethod
    def _from_file(cls, path: str | os.PathLike, meta: dict[str, Any], *args: Any, **kwargs: Any) -> DeferralPolicy:
        """The policy of a checked file: ``cls(*args, **kwargs)``; subclasses read their ``meta`` keys."""
        return cls(*args, **kwargs)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, DeferralPolicy):
            return NotImplemented
        return (
            np.array_equal(self.probabilities, other.probabilities)
            and np.array_equal(self.decisions, other.decisions)
            and self.threshold == other.threshold
            and self.method == other.method
            and self.params == other.params
            and self.permanent == other.permanent
        )

    def __repr__(self) -> str:
        T, S = self.decisions.shape
        hand_over = ", permanent" if self.permanent else ""
        return (
            f"DeferralPolicy(method={self.method!r}, T={T}, S={S}, deferred cells={int(self.decisions.sum())}"
            f"{hand_over})"
        )

    @classmethod
    def never(cls, horizon: int, n_states: int) -> DeferralPolicy:
        """The target alone: never defer."""
        return cls(np.zeros((horizon, n_states)), method="never")

    @classmethod
    def always(cls, horizon: int, n_states: int) -> DeferralPolicy:
        """The expert alone: always defer."""
        return cls(np.ones((horizon, n_states)), method="always")
