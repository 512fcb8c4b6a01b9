"""The contract every deferral agent shares (the analogue of stable-baselines3's ``BaseAlgorithm``)."""

from __future__ import annotations

import itertools
from abc import ABC, abstractmethod
from collections.abc import Iterable
from typing import Any, ClassVar

from agents.deferral import DeferralPolicy
from sltd_envs.core.checks import check_real

#: A point of an agent's grid: one value per grid parameter, in ``grid_params`` order.
GridPoint = tuple[float, ...]


class DeferralAgent(ABC):
    """Base class of the deferral agents: ``fit``, ``fit_grid``, ``name`` and ``repr``.

    An agent learns a :class:`~agents.DeferralPolicy` from batch data, a target and an
    expert policy. Its *grid parameters* (:attr:`grid_params`) are the hyper-parameters
    that :meth:`fit_grid` sweeps in one call, sharing the work that does not depend on
    them; each is also an attribute, the instance's own grid point, which :meth:`fit` fits.

    **The one form of** :meth:`fit_grid` **for new code** names the grid parameters, e.g.
    ``SLTD().fit_grid(data, target, expert, cost=[0.0, 0.1], threshold=[0.5])``, and returns
    ``{point: DeferralPolicy}`` with ``point`` a tuple in :attr:`grid_params` order (``(c, tau)``,
    ``(c, alpha)``, ``(c,)``) over the row-major Cartesian product of the lists. An omitted
    grid parameter takes the instance's own value; a keyword the agent does not have raises
    a TypeError naming it. The older positional form, one list per grid parameter in order
    (``fit_grid(data, target, expert, costs, thresholds)``), is the same call, except that an
    agent with the cost as its only grid parameter keys it by the scalar ``c``.

    Subclasses implement :meth:`_fit_grid` and :meth:`_params` and may set :attr:`name`.
    """

    #: The grid parameters of :meth:`fit_grid`, in key order; each is an attribute of the instance.
    grid_params: ClassVar[tuple[str, ...]] = ("cost",)
    #: Whether :meth:`fit_grid` takes the older positional form (the online agent never had one).
    _positional: ClassVar[bool] = True

    @property
    def name(self) -> str:
        """Display name, also the ``method`` of the returned policies."""
        return type(self).__name__

    @property
    def params(self) -> dict[str, Any]:
        """The JSON-ready hyper-parameters, as the constructor names them (what ``repr`` shows)."""
        return self._params()

    def fit(self, dataset: Any, target_policy: Any, expert_policy: Any) -> DeferralPolicy:
        """Learn the deferral policy at the instance's own grid point: its :meth:`fit_grid` entry.

        Args:
            dataset: The batch data (an :class:`~agents.EpisodeDataset`).
            target_policy, expert_policy: Tabular policies (``.table`` of shape (T, S, A)).

        Raises:
            TypeError, ValueError: for a bad dataset, or policies whose sizes disagree with it.
        """
        point = tuple(getattr(self, p) for p in self.grid_params)
        grid = {p: [v] for p, v in zip(self.grid_params, point, strict=True)}
        return self.fit_grid(dataset, target_policy, expert_policy, **grid)[point]

    def fit_grid(
        self, dataset: Any, target_policy: Any, expert_policy: Any, *lists: Iterable[float], **grid: Iterable[float]
    ) -> dict[Any, DeferralPolicy]:
        """Fit every point of a grid of the grid parameters (see the class docstring).

        Raises:
            TypeError: for a keyword that is no grid parameter, or a grid parameter given twice.
        """
        who = f"{type(self).__name__}.fit_grid"
        if len(lists) > len(self.grid_params) * self._positional:
            raise TypeError(f"{who} got too many grid lists positionally; name them ({', '.join(self.grid_params)})")
        for p in grid:
            if p not in self.grid_params:
                raise TypeError(f"{who} got an unexpected keyword argument {p!r}")
        for p, values in zip(self.grid_params, lists, strict=False):  # trailing lists may be left out
            if values is not None:
                if grid.get(p) is not None:
                    raise TypeError(f"{who} takes the {p}s positionally or as {p}=, not both")
                grid[p] = values
        fits = self._fit_grid(dataset, target_policy, expert_policy, grid)
        if len(self.grid_params) == 1 and lists and lists[0] is not None:
            return {c: g for (c,), g in fits.items()}  # the older single-cost form keys by c
        return fits

    @abstractmethod
    def _fit_grid(
        self, dataset: Any, target_policy: Any, expert_policy: Any, grid: dict[str, Iterable[float] | None]
    ) -> dict[GridPoint, DeferralPolicy]:
        """:meth:`fit_grid` keyed by :attr:`grid_params` tuples; points from :meth:`_grid` after the input checks."""

    @abstractmethod
    def _params(self) -> dict[str, Any]:
        """The JSON-ready hyper-parameters, grid parameters included, as the constructor names them."""

    def _grid(self, values: dict[str, Iterable[Any] | None]) -> list[GridPoint]:
        """The row-major product of the checked values over :attr:`grid_params`; ``None`` is the own value."""
        lists = [
            [getattr(self, p)] if values.get(p) is None else [self._check_grid(p, v) for v in values[p]]
            for p in self.grid_params
        ]
        return list(itertools.product(*lists))

    def _check_grid(self, name: str, value: Any) -> float:
        """One grid value: by default a real number >= 0, named in the plural (``"costs must be >= 0"``)."""
        return check_real(value, f"{name}s", minimum=0)

    def _policy(self, point: GridPoint, *args: Any, policy: type = DeferralPolicy, **kwargs: Any) -> DeferralPolicy:
        """A ``policy`` (DeferralPolicy) with ``method`` :attr:`name`, ``params`` :meth:`_params` at ``point``.

        ``params=`` adds keys; every other argument goes to the policy's constructor.
        """
        params = {**self._params(), **dict(zip(self.grid_params, point, strict=True)), **kwargs.pop("params", {})}
        return policy(*args, method=self.name, params=params, **kwargs)

    def __repr__(self) -> str:
        return f"{type(self).__name__}({', '.join(f'{k}={v!r}' for k, v in self._params().items())})"
