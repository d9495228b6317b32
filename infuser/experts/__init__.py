"""Privileged experts that generate the demonstrations."""

from .mlp_expert import MLPExpert as MLPExpert
from .mlp_expert import load_expert as load_expert
