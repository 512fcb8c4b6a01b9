"""The :class:`DeferralPolicy` every agent returns: g~(s, t) and g(s, t)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from sltd_envs.core.checks import check_index, check_indices, check_real
from sltd_envs.core.io import load_npz, save_npz
from sltd_envs.core.policies import TabularPolicy
from sltd_envs.core.tabular import validate_policy_table

#: Version of the on-disk layout written by :meth:`DeferralPolicy.save`. Version 2 added
#: the ``permanent`` flag; version 3 the ``acting_policy`` (the table that acts where the
#: rule does not defer, when it is not the target). Older files still load (version 1 as
#: non-permanent policies, versions 1 and 2 with the target acting). Each bump, not merely a
#: new key, is there because a reader that ignored the new entry would silently evaluate
#: another composed policy (a per-step rule for a hand-over, the target for a recommender).
POLICY_FORMAT_VERSION = 3
#: Every format version :meth:`DeferralPolicy.load` reads.
READABLE_POLICY_VERSIONS = (1, 2, 3)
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
        acting_policy: The :class:`~sltd_envs.TabularPolicy` that acts where the rule does
            not defer, e.g. Mozannar's own recommender (``act="recommender"``); ``None``
            (the default) means the target policy the rule is evaluated with. Its table
            must cover the rule's (T, S). Everything that composes a rule with policies
            (:func:`agents.evaluate`, :func:`agents.evaluate_many`,
            :func:`agents.exact_value`, :func:`agents.identifiable_share`, the trajectory
            records) goes through :func:`acting_table` / :func:`acting_policy_of`, so the
            acting policy replaces the target wherever the target would act; code that
            cannot honour it refuses the rule (:func:`refuse_acting_policy`).

    Raises:
        ValueError: on shapes that disagree, values outside [0, 1], NaN, a non-finite
            threshold, or params that JSON cannot hold.
        TypeError: for a threshold that is not a real number, a method that is not a
            string, or an acting policy that is not a TabularPolicy.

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
        acting_policy: TabularPolicy | None = None,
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
        if acting_policy is not None:
            if not isinstance(acting_policy, TabularPolicy):
                raise TypeError(f"acting_policy must be a TabularPolicy or None, got {type(acting_policy).__name__}")
            if acting_policy.table.shape[:2] != p.shape:
                raise ValueError(
                    f"acting_policy covers (T, S) = {acting_policy.table.shape[:2]} but the rule has {p.shape}"
                )
        self.acting_policy = acting_policy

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
        if self.acting_policy is not None:
            arrays["acting_table"] = self.acting_policy.table
        return save_npz(path, arrays, self._metadata(), kind=POLICY_KIND, version=POLICY_FORMAT_VERSION)

    def _metadata(self) -> dict[str, Any]:
        """The JSON metadata :meth:`save` writes; subclasses add their own keys."""
        meta = {"threshold": self.threshold, "method": self.method, "params": self.params, "permanent": self.permanent}
        # The acting policy's name travels beside its table (``acting_table``); its env_id is
        # never saved, as for every TabularPolicy.
        meta["acting_policy"] = None if self.acting_policy is None else self.acting_policy.name
        return meta

    @classmethod
    def load(cls, path: str | os.PathLike) -> DeferralPolicy:
        """Read a policy written by :meth:`save` (any of :data:`READABLE_POLICY_VERSIONS`).

        Version-1 files predate the ``permanent`` flag and load as per-step rules; files
        before version 3 have no acting policy (the target acts). A subclass's ``load``
        also restores what its ``_metadata`` added (``_from_file``).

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
        acting_name = meta.get("acting_policy")
        if (acting_name is None) != ("acting_table" not in arrays):
            raise ValueError(f"{path} is corrupt: acting_policy and acting_table must come together")
        acting = None
        try:
            if acting_name is not None:
                if not isinstance(acting_name, str):
                    raise ValueError(f"acting_policy must be a name (a string), got {acting_name!r}")
                if arrays["acting_table"].dtype.kind != "f":
                    raise ValueError(f"acting_table must be a float array, got dtype {arrays['acting_table'].dtype}")
                acting = TabularPolicy(validate_policy_table(arrays["acting_table"], "acting_table"), name=acting_name)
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
                acting_policy=acting,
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
            and _same_acting(self.acting_policy, other.acting_policy)
        )

    def __repr__(self) -> str:
        T, S = self.decisions.shape
        hand_over = ", permanent" if self.permanent else ""
        acting = "" if self.acting_policy is None else f", acting_policy={self.acting_policy.name!r}"
        return (
            f"DeferralPolicy(method={self.method!r}, T={T}, S={S}, deferred cells={int(self.decisions.sum())}"
            f"{hand_over}{acting})"
        )

    @classmethod
    def never(cls, horizon: int, n_states: int) -> DeferralPolicy:
        """The target alone: never defer."""
        return cls(np.zeros((horizon, n_states)), method="never")

    @classmethod
    def always(cls, horizon: int, n_states: int) -> DeferralPolicy:
        """The expert alone: always defer."""
        return cls(np.ones((horizon, n_states)), method="always")


def _same_acting(a: TabularPolicy | None, b: TabularPolicy | None) -> bool:
    """Equal acting policies: both None, or the same name and table (env ids are never saved)."""
    if a is None or b is None:
        return a is b
    return a.name == b.name and np.array_equal(a.table, b.table)


def acting_policy_of(rule: Any, target_policy: Any) -> Any:
    """The policy that acts where ``rule`` does not defer: its ``acting_policy``, else the target.

    The one place where a rule's acting policy replaces the target, for code that steps
    policies (``action_probs``); :func:`acting_table` is its counterpart for tables. Any
    object with a non-None ``acting_policy`` attribute counts (duck-typed, as
    ``permanent``), so a rule of another class opts in the same way.
    """
    acting = getattr(rule, "acting_policy", None)
    return target_policy if acting is None else acting


def acting_table(rule: Any, target_table: np.ndarray, *, strict: bool = True) -> np.ndarray:
    """The (T, S, A) table that acts where ``rule`` does not defer, for code that works on tables.

    OPE, the uncertainty decomposition, exact values and the CLI call this instead of
    using the target's table directly, so that a rule with its own ``acting_policy`` (e.g.
    Mozannar's recommender) is composed with *its* policy. For a bare array of decisions
    or a rule without an acting policy it returns ``target_table`` itself (not a copy, so
    existing results stay bitwise the same).

    Args:
        rule: A :class:`DeferralPolicy`, any object with ``acting_policy``, or an array.
        target_table: The target's (T, S, A) table.
        strict: Refuse an acting table whose shape differs from ``target_table``'s; a
            caller that pads or checks shapes itself (:func:`agents.exact_value`, whose
            tables may leave out a sink state) passes ``False``.

    Raises:
        ValueError: when ``strict`` and the acting table's shape differs from ``target_table``'s.
    """
    acting = getattr(rule, "acting_policy", None)
    if acting is None:
        return target_table
    table = np.asarray(getattr(acting, "table", acting), dtype=np.float64)
    if strict and table.shape != np.shape(target_table):
        raise ValueError(
            f"deferral_policy.acting_policy has shape {table.shape} but the target's table has {np.shape(target_table)}"
        )
    return table


def refuse_acting_policy(rule: Any, where: str) -> None:
    """Raise where ``rule`` has its own acting policy and ``where`` cannot honour it.

    Refusing is the only safe answer there: ignoring the acting policy would silently
    report the figures of another composed policy (the target's instead of the rule's own).

    Raises:
        ValueError: naming ``where``, when ``rule.acting_policy`` is not None.
    """
    if getattr(rule, "acting_policy", None) is not None:
        raise ValueError(
            f"{where} does not support a deferral policy with its own acting_policy "
            f"({rule.acting_policy.name!r}); it composes the rule with the target only"
        )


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
