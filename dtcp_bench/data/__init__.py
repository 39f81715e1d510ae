"""Expert demonstration datasets: schema, atomic episode writer, verifier and a (torch) frame Dataset."""

from dtcp_bench.data.schema import (
    FIELDS,
    SCHEMA_VERSION,
    DatasetError,
    EpisodeMetadata,
    FieldSpec,
    MissingFieldError,
)
from dtcp_bench.data.verify import Problem, verify
from dtcp_bench.data.writer import DatasetRoot, Episode, EpisodeWriter, load_episode

__all__ = [
    "FIELDS",
    "SCHEMA_VERSION",
    "DatasetError",
    "DatasetRoot",
    "Episode",
    "EpisodeMetadata",
    "EpisodeWriter",
    "FieldSpec",
    "MissingFieldError",
    "Problem",
    "load_episode",
    "verify",
]
