"""Export an :class:`~agents.EpisodeDataset` to Minari and load Minari datasets back.

Minari (``pip install 'sltd[minari]'``) stores episodes in the same layout as ours:
``L + 1`` observations and ``L`` actions, rewards, terminations and truncations. We build
``minari.data_collector.EpisodeBuffer`` objects straight from our arrays and call
``minari.create_dataset_from_buffers`` (its ``DataCollector`` needs jax, and the
maintainers give this route for "create a dataset from numpy"). The step index of every
observation travels in ``infos["t"]`` so time-indexed agents get it back exactly.

Datasets live under ``$MINARI_DATASETS_PATH`` (default ``~/.minari/datasets``).
"""

from __future__ import annotations

import shutil
import warnings
from typing import Any

import numpy as np

from agents.data import Episode, EpisodeDataset
from sltd_envs import V0_NOT_OUT_OF_DATE, __version__
from sltd_envs.core.checks import check_bool

#: Minari's notices when a dataset has no env: with our spaces passed explicitly, nothing is missing.
_NO_ENV_NOTICES = (r"`eval_env` is set to None", r"env_spec is None")


def _minari():
    try:
        import minari
        from minari.data_collector import EpisodeBuffer
    except ImportError as err:  # pragma: no cover - depends on the extra
        raise ImportError("Minari interop needs the minari extra: pip install 'sltd[minari]'") from err
    return minari, EpisodeBuffer


def to_minari(
    dataset: EpisodeDataset,
    dataset_id: str,
    *,
    env: Any = None,
    eval_env: Any = None,
    algorithm_name: str | None = None,
    author: str = "unknown",
    author_email: str = "unknown",
    code_permalink: str | None = None,
    description: str | None = None,
    overwrite: bool = False,
):
    """Write ``dataset`` as a local Minari dataset and return the ``MinariDataset``.

    Every field Minari asks for is passed, so a plain call raises no warnings.

    Args:
        dataset: Our episodes.
        dataset_id: Minari id, e.g. ``"sltd/synthetic-expert-v0"`` (namespace/name-version).
        env: Env id or spec to record (defaults to the dataset's ``metadata["env_id"]``).
        eval_env: Env id or spec to evaluate on (defaults to ``env``).
        algorithm_name: Name of the behaviour policy (defaults to ``metadata["policy"]``).
        author, author_email: Who made the dataset.
        code_permalink: Link to the code that made it (defaults to naming this sltd release
            and function).
        description: Free text (defaults to a one-line summary of the episodes).
        overwrite: Replace a local dataset of the same id instead of refusing.

    Raises:
        ValueError: if a dataset with this id exists and ``overwrite`` is False.
    """
    minari, EpisodeBuffer = _minari()
    check_bool(overwrite, "overwrite")
    target = minari.storage.get_dataset_path(dataset_id)
    if target.exists() and not overwrite:
        raise ValueError(
            f"a Minari dataset {dataset_id!r} already exists at {target}; pass overwrite=True to replace it"
        )
    buffers = []
    for i, ep in enumerate(dataset):
        t_obs = np.concatenate([ep.timesteps, [ep.timesteps[-1] + 1]])
        buffers.append(
            EpisodeBuffer(
                id=i,
                observations=np.array(ep.observations),
                actions=np.array(ep.actions),
                rewards=list(np.asarray(ep.rewards, dtype=np.float64)),
                terminations=list(np.asarray(ep.terminations, dtype=bool)),
                truncations=list(np.asarray(ep.truncations, dtype=bool)),
                infos={"t": t_obs.astype(np.int64)},
            )
        )
    env = env if env is not None else dataset.metadata.get("env_id")
    policy = str(dataset.metadata.get("policy", "unknown"))
    if description is None:
        description = (
            f"{dataset.n_episodes} episodes ({dataset.n_transitions} steps, horizon {dataset.horizon}) "
            f"of {_env_name(env)} under the behaviour policy {policy}, exported by sltd {__version__}"
        )
    # overwrite=True: Minari refuses to write over a dataset, so the old one steps aside and
    # comes back if the write fails; a failed write never leaves a half-written dataset.
    backup = target.with_name(target.name + ".replaced")
    if target.exists():
        shutil.rmtree(backup, ignore_errors=True)
        target.rename(backup)
    try:
        with warnings.catch_warnings():
            # Minari re-makes the env; Gymnasium calls v0 "out of date" beside v1, wrongly here.
            warnings.filterwarnings("ignore", message=V0_NOT_OUT_OF_DATE, category=DeprecationWarning)
            if env is None:
                for notice in _NO_ENV_NOTICES:
                    warnings.filterwarnings("ignore", message=notice, category=UserWarning)
            ds = minari.create_dataset_from_buffers(
                dataset_id=dataset_id,
                buffer=buffers,
                env=env,
                eval_env=eval_env if eval_env is not None else env,
                algorithm_name=algorithm_name or policy,
                author=author,
                author_email=author_email,
                code_permalink=code_permalink or f"sltd {__version__}: agents.interop.minari.to_minari",
                description=description,
                observation_space=dataset.observation_space,
                action_space=dataset.action_space,
            )
    except BaseException:
        shutil.rmtree(target, ignore_errors=True)
        if backup.exists():
            backup.rename(target)
        raise
    shutil.rmtree(backup, ignore_errors=True)
    return ds


def _env_name(env: Any) -> str:
    """An env id for a description: from an id, an ``EnvSpec`` or an env."""
    if env is None or isinstance(env, str):
        return env or "an unregistered env"
    spec = getattr(env, "spec", None) or env  # an env has a spec; a spec is its own
    return str(getattr(spec, "id", None) or type(env).__name__)


def from_minari(source: Any, *, horizon: int | None = None) -> EpisodeDataset:
    """Load a Minari dataset (an id or a ``MinariDataset``) as an :class:`EpisodeDataset`.

    Args:
        source: A local dataset id or a loaded ``MinariDataset``.
        horizon: The env horizon T; defaults to the longest episode (or the recorded
            ``infos["t"]`` maximum, when present).

    Raises:
        ValueError: if the dataset's spaces are not Discrete/Box with Discrete actions, or
            its episodes are malformed (the :class:`EpisodeDataset` checks apply: a recorded
            ``infos["t"]`` must count 0, 1, ... in each episode).
    """
    minari, _ = _minari()
    ds = minari.load_dataset(source) if isinstance(source, str) else source
    episodes = []
    max_t = 0
    for ep in ds.iterate_episodes():
        L = len(ep.rewards)
        o = np.asarray(ep.observations)
        if o.shape[0] != L + 1:
            raise ValueError(f"episode {ep.id} has {o.shape[0]} observations for {L} steps (expected {L + 1})")
        t_info = ep.infos.get("t") if isinstance(ep.infos, dict) else None
        t = np.asarray(t_info)[:L] if t_info is not None else np.arange(L)
        max_t = max(max_t, int(t.max()) + 1)
        episodes.append(
            Episode(
                o,
                np.asarray(ep.actions),
                np.asarray(ep.rewards, dtype=np.float64),
                t,
                np.asarray(ep.terminations, dtype=bool),
                np.asarray(ep.truncations, dtype=bool),
            )
        )
    if not episodes:
        raise ValueError("the Minari dataset has no episodes")
    meta = {
        "env_id": getattr(ds.spec, "env_spec", None) and ds.spec.env_spec.id,
        "source": "minari",
        "dataset_id": ds.spec.dataset_id,
    }
    return EpisodeDataset.from_episodes(
        episodes,
        observation_space=ds.observation_space,
        action_space=ds.action_space,
        horizon=horizon if horizon is not None else max_t,
        metadata=meta,
    )
