"""Offline deferral agents, batch data and evaluation for sequential learning-to-defer."""

from agents.data import DATASET_FORMAT_VERSION, Episode, EpisodeDataset, collect

__all__ = ["DATASET_FORMAT_VERSION", "Episode", "EpisodeDataset", "collect"]
