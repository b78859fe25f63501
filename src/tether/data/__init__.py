"""Datasets: the columnar Dataset, its validation, the file formats it is read from and written
to, and the registry of dataset names that suites plug into."""

from tether.data.dataset import Dataset, fingerprint, load_file
from tether.data.formats import save
from tether.data.registry import load_any
from tether.data.spaces import ActionSpace, Box, Discrete, space_from_gymnasium
from tether.errors import DatasetError

# The importers below are imported on first use: `import tether` pays for neither pyarrow,
# h5py nor minari.


def import_table(source, mapping=None, **columns) -> Dataset:
    """An event-log table (a .csv or .parquet path, or a pyarrow Table) as a Dataset; see
    tether.data.formats.table.import_table."""
    from tether.data.formats.table import import_table as _import

    return _import(source, mapping, **columns)


def import_sql(query: str, db: str, mapping=None, **columns) -> Dataset:
    """The event-log table a SQL query returns (db: sqlite:///PATH or postgresql://...)."""
    from tether.data.formats.sql import import_sql as _import

    return _import(query, db, mapping, **columns)


def read_minari(ref) -> Dataset:
    """A local Minari dataset, by id (under MINARI_DATASETS_PATH) or by folder."""
    from tether.data.formats.minari import read_minari as _read

    return _read(ref)


def write_minari(dataset: Dataset, out=None, dataset_id: str | None = None):
    """Write a Dataset as a Minari dataset folder, or by id under MINARI_DATASETS_PATH."""
    from tether.data.formats.minari import write_minari as _write

    return _write(dataset, out, dataset_id=dataset_id)


def __getattr__(name):
    if name == "TableMapping":
        from tether.data.formats.table import TableMapping

        return TableMapping
    raise AttributeError(f"module 'tether.data' has no attribute {name!r}")


__all__ = ["ActionSpace", "Box", "Dataset", "DatasetError", "Discrete", "TableMapping",
           "fingerprint", "import_sql", "import_table", "load_file", "load_any", "read_minari", "save",
           "space_from_gymnasium", "write_minari"]
