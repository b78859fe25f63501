"""Event-log tables from a SQL query against SQLite or PostgreSQL, into a Dataset.

The query's result is converted exactly as a CSV or Parquet table is (formats/table.py); the
database is opened read-only and the URL's password never appears in a message.
"""

from __future__ import annotations

import os
import re
import sqlite3
from pathlib import Path

import pyarrow as pa

from tether.data.dataset import Dataset
from tether.data.formats.table import dataset_from_table, resolve_mapping
from tether.errors import DatasetError
from tether.extras import require

SCHEMES = ("sqlite:///", "postgresql://", "postgres://")


def shown(url: str) -> str:
    """The URL without its password, for messages."""
    return re.sub(r"^(\w+://[^:/@]*):[^@/]*@", r"\1:***@", url)


def read_query(query: str, db: str) -> pa.Table:
    """The result of one SELECT as an Arrow table; DatasetError naming the database if it fails."""
    if db.startswith("sqlite:///"):
        columns, rows = _sqlite(query, db)
    elif db.startswith(("postgresql://", "postgres://")):
        columns, rows = _postgres(query, db)
    else:
        raise DatasetError(
            f"cannot tell the database of {shown(db)!r}: --db must start with one of "
            f"{', '.join(SCHEMES)} (e.g. sqlite:///logs.db, postgresql://user@host:5432/name)"
        )
    dupes = sorted({c for c in columns if columns.count(c) > 1})
    if dupes:
        raise DatasetError(f"the query returns two columns named {dupes[0]!r}; give them "
                           f"distinct names with AS in {shown(db)}")
    values = list(zip(*rows, strict=True)) if rows else [() for _ in columns]
    return pa.table({c: _arrow(v) for c, v in zip(columns, values, strict=True)})


def import_sql(query: str, db: str, mapping=None, **columns) -> Dataset:
    """The event-log table a query returns, as a Dataset (see formats.table.import_table)."""
    m = resolve_mapping(mapping, columns)
    return dataset_from_table(read_query(query, db), m, origin=f"the query result from {shown(db)}")


def _arrow(values) -> pa.Array:
    # SQLite columns may mix types (a text 'n/a' among numbers); as text, the table conversion
    # then names the row of the value that is not a number.
    try:
        return pa.array(values)
    except (pa.ArrowInvalid, pa.ArrowTypeError):
        return pa.array([None if v is None else str(v) for v in values], type=pa.string())


def _sqlite(query: str, db: str):
    path = Path(db[len("sqlite:///"):])
    if not path.is_file():
        raise DatasetError(f"no such SQLite database: {path} (from --db {db})")
    try:
        con = sqlite3.connect(f"{path.resolve().as_uri()}?mode=ro", uri=True)
    except sqlite3.Error as e:
        raise DatasetError(f"cannot open the SQLite database {path}: {e}") from None
    try:
        cur = con.execute(query)
        if cur.description is None:
            raise DatasetError(f"the query returns no table (is it a SELECT?) in {db}")
        return [d[0] for d in cur.description], cur.fetchall()
    except sqlite3.Error as e:
        raise DatasetError(f"the query failed in {db}: {e}") from None
    finally:
        con.close()


def _postgres(query: str, db: str):
    psycopg = require("psycopg", extra="sql", feature="reading from PostgreSQL (--db postgresql://...)")

    where = shown(db)
    try:
        con = psycopg.connect(db, connect_timeout=int(os.environ.get("TETHER_DB_TIMEOUT", "10")))
    except psycopg.Error as e:
        raise DatasetError(f"cannot connect to {where}: {' '.join(str(e).split())}") from None
    try:
        con.read_only = True
        with con.cursor() as cur:
            cur.execute(query)
            if cur.description is None:
                raise DatasetError(f"the query returns no table (is it a SELECT?) in {where}")
            return [d.name for d in cur.description], cur.fetchall()
    except psycopg.Error as e:
        raise DatasetError(f"the query failed in {where}: {' '.join(str(e).split())}") from None
    finally:
        con.close()
