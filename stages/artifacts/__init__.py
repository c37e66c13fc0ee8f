"""HDF5 artifact schema, provenance and atomic writes."""
from .atomic import atomic_path
from .batch import BatchWriter
from .lock import OutputLock, StaleLockWarning
from .h5 import (REQUIRED, SCHEMA_VERSION, ArtifactError, file_input, is_up_to_date, open_h5, query_datasets,
                 query_group, query_names, read_meta, sha256_file, write_h5)
from .hashcache import id_algorithm, scene_digest

__all__ = ["BatchWriter", "OutputLock", "StaleLockWarning", "REQUIRED", "SCHEMA_VERSION", "ArtifactError", "atomic_path", "file_input", "is_up_to_date", "open_h5",
           "id_algorithm",
           "query_datasets", "query_group", "query_names", "read_meta", "scene_digest", "sha256_file", "write_h5"]
