"""Episodes to sharded ArrayRecord datasets, norm stats, the grain loader, LeRobot import/export.

The writing side is importable without grain or jax-heavy modules:
``from data_pipeline import Episode, DatasetWriter, Dataset``.
"""

from data_pipeline.manifest import DatasetError
from data_pipeline.reader import Dataset
from data_pipeline.schema import Episode, EpisodeError
from data_pipeline.writer import DatasetWriter

__all__ = ["Dataset", "DatasetError", "DatasetWriter", "Episode", "EpisodeError"]
