"""Datasets: the columnar Dataset, its validation, and the file formats it is read from and written to."""

from tether.data.dataset import Dataset
from tether.data.formats import load
from tether.data.spaces import ActionSpace, Box, Discrete, space_from_gymnasium
from tether.errors import DatasetError

__all__ = ["ActionSpace", "Box", "Dataset", "DatasetError", "Discrete", "load", "space_from_gymnasium"]
