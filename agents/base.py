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
    a TypeError naming it. (Older positional forms, documented by each agent, keep working.)

    Subclasses implement :meth:`fit_grid` and :meth:`_params` and may set :attr:`name`.
    """

    #: The grid parameters of :meth:`fit_grid`, in key order; each is an attribute of the instance.
    grid_params: ClassVar[tuple[str, ...]] = ("cost",)

    @property
    def name(self) -> str:
        """Display name, also the ``method`` of the returned policies."""
        return type(self).__name__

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

    @abstractmethod
    def fit_grid(
        self, dataset: Any, target_policy: Any, expert_policy: Any, **grid: Iterable[float]
    ) -> dict[Any, DeferralPolicy]:
        """Fit every point of a grid of the grid parameters (see the class docstring)."""

    @abstractmethod
    def _params(self) -> dict[str, Any]:
        """The JSON-ready hyper-parameters, grid parameters included, as the constructor names them."""

    def _grid(self, **values: Iterable[Any] | None) -> list[GridPoint]:
        """The row-major product of the checked values over :attr:`grid_params`; ``None`` is the own value."""
        lists = [
            [getattr(self, p)] if values.get(p) is None else [self._check_grid(p, v) for v in values[p]]
            for p in self.grid_params
        ]
        return list(itertools.product(*lists))

    def _check_grid(self, name: str, value: Any) -> float:
        """One grid value: by default a real number >= 0, named in the plural (``"costs must be >= 0"``)."""
        return check_real(value, f"{name}s", minimum=0)

    def _cost_grid(self, costs: Iterable[Any] | None, cost: Iterable[Any] | None) -> list[GridPoint]:
        """:meth:`_grid` of an agent whose only grid parameter is the cost, given positionally or as ``cost=``."""
        if costs is not None and cost is not None:
            raise TypeError(f"{type(self).__name__}.fit_grid takes the costs positionally or as cost=, not both")
        return self._grid(cost=cost if costs is None else costs)

    def _policy(self, point: GridPoint, *args: Any, policy: type = DeferralPolicy, **kwargs: Any) -> DeferralPolicy:
        """A ``policy`` (DeferralPolicy) with ``method`` :attr:`name`, ``params`` :meth:`_params` at ``point``.

        ``params=`` adds keys; every other argument goes to the policy's constructor.
        """
        params = {**self._params(), **dict(zip(self.grid_params, point, strict=True)), **kwargs.pop("params", {})}
        return policy(*args, method=self.name, params=params, **kwargs)

    def __repr__(self) -> str:
        return f"{type(self).__name__}({', '.join(f'{k}={v!r}' for k, v in self._params().items())})"
