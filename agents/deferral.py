"""The :class:`DeferralPolicy` every agent returns: g~(s, t) and g(s, t)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from sltd_envs.core.checks import check_index, check_indices, check_real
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
        params: Hyper-parameters (cost, threshold, ...), saved with the policy: numbers,
            strings, bools, ``None``, lists and string-keyed dicts of them. numpy scalars and
            arrays are stored as the plain Python values JSON writes, so every policy saves.
        arrays: Extra named numeric arrays saved with the policy (e.g. value estimates).
        permanent: Whether a deferral hands over *for good*: once ``g(s, t)`` defers, the
            expert acts for the rest of the episode, whatever ``g`` says later (the
            Augmented-MDP baseline). ``False`` (the default) is the per-step rule of SLTD,
            where control returns to the target as soon as ``g`` stops deferring.
            :meth:`defer` stays a per-(s, t) query ("hand over here if not yet handed
            over"); :func:`agents.evaluate` and :func:`agents.exact_value` track the mode.

    Raises:
        ValueError: on shapes that disagree, values outside [0, 1], NaN, a non-finite
            threshold, or params that JSON cannot hold.
        TypeError: for a threshold that is not a real number or a method that is not a string.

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
        threshold = check_real(threshold, "threshold")  # before the comparison: NaN would defer nowhere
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
        self.threshold = threshold
        if not isinstance(method, str):
            raise TypeError(f"method must be a string, got {type(method).__name__}")
        self.method = method
        if params is not None and not isinstance(params, dict):
            raise TypeError(f"params must be a dict, got {type(params).__name__}")
        self.params = _json_ready(params or {}, "params")
        self.arrays = {k: _numeric_array(v, f"arrays[{k!r}]") for k, v in (arrays or {}).items()}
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
        threshold = meta.get("threshold", 0.5)
        if isinstance(threshold, bool) or not isinstance(threshold, (int, float)) or not np.isfinite(threshold):
            raise ValueError(f"{path} is corrupt: threshold must be a finite number, got {threshold!r}")
        method = meta.get("method", "custom")
        if not isinstance(method, str):
            raise ValueError(f"{path} is corrupt: method must be a string, got {method!r}")
        params = meta.get("params", {})
        if not isinstance(params, dict):
            raise ValueError(f"{path} is corrupt: params must be a JSON object, got {params!r}")
        for key, arr in arrays.items():
            if (key == "probabilities" or key.startswith("extra_")) and arr.dtype.kind not in "biuf":
                raise ValueError(f"{path} is corrupt: {key} must be a numeric array, got dtype {arr.dtype}")
        extras = {k[len("extra_") :]: v for k, v in arrays.items() if k.startswith("extra_")}
        try:
            return cls._from_file(
                path,
                meta,
                arrays["probabilities"],
                arrays["decisions"],
                threshold=threshold,
                method=method,
                params=params,
                arrays=extras,
                permanent=permanent,
            )
        except (TypeError, ValueError) as err:
            if str(path) in str(err):
                raise
            raise ValueError(f"{path} is corrupt: {err}") from None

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


def _json_ready(value: Any, where: str) -> Any:
    """``value`` as the plain Python values JSON writes (numpy scalars and arrays converted).

    Raises:
        ValueError: naming the entry (``where``) that JSON cannot hold.
    """
    if value is None or (isinstance(value, (bool, str, int, float)) and not isinstance(value, np.generic)):
        return value
    if isinstance(value, np.generic | np.ndarray) and value.dtype.kind in "biuf":
        return _json_ready(value.tolist(), where)  # tolist gives Python bools, ints and floats
    if isinstance(value, dict):
        for k in value:
            if not isinstance(k, str):
                raise ValueError(f"{where} keys must be strings, got {k!r}")
        return {k: _json_ready(v, f"{where}[{k!r}]") for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_ready(v, f"{where}[{i}]") for i, v in enumerate(value)]
    raise ValueError(
        f"{where} must be JSON-ready (None, a bool, number or string, or lists and dicts of them), "
        f"got {type(value).__name__}"
    )


def _numeric_array(value: Any, where: str) -> np.ndarray:
    """``value`` as a float64 array; a string or object array is refused, naming ``where``."""
    arr = np.asarray(value)
    if arr.dtype.kind not in "biuf":
        raise ValueError(f"{where} must be a numeric array, got dtype {arr.dtype}")
    return arr.astype(np.float64, copy=False)
