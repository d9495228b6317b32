"""Datasets of multi-rate demonstrations and their collection."""

from infuser.sim.data.collect import collect_episodes as collect_episodes
from infuser.sim.data.collect import collect_to_store as collect_to_store
from infuser.sim.data.collect import expert_episode as expert_episode
from infuser.sim.data.dataset import DatasetError as DatasetError
from infuser.sim.data.dataset import load_episodes as load_episodes
from infuser.sim.data.dataset import read_episode as read_episode
