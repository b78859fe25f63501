"""The JSON header every tether file carries next to its arrays: format version, action space,
metadata."""

from __future__ import annotations

import json

from tether.data.spaces import ActionSpace, space_from_dict
from tether.errors import DatasetError

FORMAT_VERSION = 1


def header_json(dataset) -> str:
    """The header of a Dataset, as the formats store it."""
    header = {
        "format_version": FORMAT_VERSION,
        "action_space": dataset.action_space.to_dict(),
        "metadata": dataset.metadata,
    }
    try:
        return json.dumps(header)
    except (TypeError, ValueError) as e:
        raise DatasetError(f"metadata of {dataset.origin} cannot be stored as JSON: {e}") from None


def parse_header(raw: str | bytes, origin: str) -> tuple[ActionSpace, dict]:
    """The action space and metadata of a stored header; DatasetError naming origin if unusable."""
    try:
        header = json.loads(raw)
        version = header["format_version"]
        if not isinstance(version, int) or version > FORMAT_VERSION:
            raise DatasetError(
                f"{origin} has tether format_version {version!r}; this tether reads up to "
                f"{FORMAT_VERSION}"
            )
        space = space_from_dict(header["action_space"])
        metadata = header["metadata"]
    except (ValueError, KeyError, TypeError, AttributeError) as e:
        raise DatasetError(
            f"{origin} has an unreadable tether header ({type(e).__name__}: {e})"
        ) from None
    if not isinstance(metadata, dict):
        raise DatasetError(f"{origin} has tether metadata that is not a JSON object")
    return space, metadata
