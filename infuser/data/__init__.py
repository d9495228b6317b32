"""Datasets of multi-rate demonstrations and their collection."""

from .collect import collect_episodes as collect_episodes
from .collect import collect_to_store as collect_to_store
from .collect import expert_episode as expert_episode
from .dataset import DatasetError as DatasetError
from .dataset import load_episodes as load_episodes
from .dataset import read_episode as read_episode
