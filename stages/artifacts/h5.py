"""HDF5 artifacts: one file per stage, with provenance on the root and validation on read.

Root attributes on every file:
  format          scene | scene_features | matches | poses | render_map
  schema_version  int, :data:`SCHEMA_VERSION`
  gsvisloc_version
  config          the resolved stage config, JSON
  inputs          JSON {role: {"path": ..., "sha256" or "blake3": ...} or {"scene_id"/"model_id": ...}}
  scene_id        digest of the source PLY bytes: ``blake3:<hex>`` (bare hex: sha256, from older versions)
  scene_id_algorithm  blake3 | sha256 (what scene_id is; absent in files from before BLAKE3)
  model_id        sha256 of the weights, where a network ran

Per-query groups are nested on '/' as hloc does (``seq-01/frame-000000.color.png`` is a group ``frame-...``
inside ``seq-01``) and carry the attribute ``query_name``.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Callable

from ..errors import InputError
from .atomic import atomic_path
from .hashcache import id_algorithm, sha256_file

SCHEMA_VERSION = 1
REQUIRED = {
    "scene": ["gaussians/means", "gaussians/quats_wxyz", "gaussians/scales", "gaussians/opacities",
              "gaussians/sh", "gaussians/source_index"],
    "scene_features": ["points", "features"],
    "matches": [],
    "poses": [],
    "render_map": ["points3D", "descriptors", "view_index", "views/cam_from_world"],
}
# datasets every query group of a format holds (a group without one is an incomplete file, not a crash)
REQUIRED_PER_QUERY = {
    "matches": ["keypoints", "points3D", "scores"],
    "poses": ["success", "num_matches", "num_inliers"],
}


class ArtifactError(InputError):
    """An artifact that is missing, not HDF5, of another format or version, or incomplete."""


def file_input(path: str | Path, digest: str | None = None) -> dict:
    """An input file's provenance: its path and digest (sha256 unless ``digest`` is a ``blake3:`` scene_id)."""
    path = Path(path)
    if digest is not None and id_algorithm(digest) != "sha256":
        algo, hexd = digest.split(":", 1)
        return {"path": str(path.resolve()), algo: hexd}
    return {"path": str(path.resolve()), "sha256": digest or sha256_file(path)}


def _version() -> str:
    from .. import __version__

    return __version__


def write_h5(path: str | Path, fmt: str, *, config: dict, inputs: dict, scene_id: str,
             fill: Callable[["h5py.File"], None], model_id: str | None = None) -> Path:
    """Write an artifact atomically: root attributes, then ``fill(file)`` adds the datasets."""
    import h5py

    if fmt not in REQUIRED:
        raise ValueError(f"unknown artifact format {fmt!r}")
    path = Path(path)
    with atomic_path(path) as tmp:
        with h5py.File(tmp, "w") as f:
            f.attrs["format"] = fmt
            f.attrs["schema_version"] = SCHEMA_VERSION
            f.attrs["gsvisloc_version"] = _version()
            f.attrs["config"] = json.dumps(config, sort_keys=True)
            f.attrs["inputs"] = json.dumps(inputs, sort_keys=True)
            f.attrs["scene_id"] = scene_id
            f.attrs["scene_id_algorithm"] = id_algorithm(scene_id)
            if model_id is not None:
                f.attrs["model_id"] = model_id
            fill(f)
    return path


def open_h5(path: str | Path, fmt: str, *, scene_id: str | None = None) -> "h5py.File":
    """Open an artifact for reading after checking format, version, required datasets and scene_id.

    Raises ArtifactError with one line naming the file and the fault.
    """
    import h5py

    path = Path(path)
    if not path.is_file():
        raise ArtifactError(f"no such {fmt} file", path)
    if not h5py.is_hdf5(path):
        raise ArtifactError(f"not an HDF5 file (expected a gsvisloc {fmt} artifact)", path)
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise ArtifactError(f"cannot open HDF5 file ({e})", path) from None
    try:
        got = _attr(f, "format")
        if got != fmt:
            raise ArtifactError(f"is a {got or 'non-gsvisloc'} file, expected format {fmt!r}", path)
        _check_version(f, path)
        for key in ("config", "inputs", "scene_id"):
            if key not in f.attrs:
                raise ArtifactError(f"root attribute {key!r} is missing", path)
        missing = [d for d in REQUIRED[fmt] if not isinstance(f.get(d), h5py.Dataset)]
        if missing:
            raise ArtifactError(f"incomplete {fmt} file: missing datasets {', '.join(missing)}", path)
        if scene_id is not None and _attr(f, "scene_id") != scene_id:
            theirs, ours = id_algorithm(_attr(f, "scene_id")), id_algorithm(scene_id)
            if theirs != ours:
                raise ArtifactError(f"its scene_id is a {theirs} digest and the scene in use has a {ours} one "
                                    f"(made by another gsvisloc version): rerun the stage that wrote it", path)
            raise ArtifactError(f"scene_id {_attr(f, 'scene_id')[:19]}… does not match the scene in use "
                                f"({scene_id[:19]}…): files from different scenes", path)
    except BaseException:
        f.close()
        raise
    return f


def _check_version(f: "h5py.File", path: Path) -> None:
    """A file of another schema_version is refused with a hint that says which side is out of date."""
    raw = f.attrs.get("schema_version")
    try:
        version = int(raw)
    except (TypeError, ValueError):
        raise ArtifactError(f"schema_version {raw!r} is missing or not an integer", path) from None
    if version > SCHEMA_VERSION:
        raise ArtifactError(f"schema_version {version} is not supported (this gsvisloc reads 1..{SCHEMA_VERSION}): "
                            "it was written by a newer gsvisloc; upgrade gsvisloc", path)
    if version < 1:
        raise ArtifactError(f"schema_version {version} is not supported (this gsvisloc reads 1..{SCHEMA_VERSION}): "
                            "it was written by an older gsvisloc; rerun the stage that made it", path)


def query_datasets(f: "h5py.File", name: str, fmt: str, path: str | Path) -> "h5py.Group":
    """The group of query ``name``, checked to hold every dataset its format requires."""
    import h5py

    g = f.get(name)
    if not isinstance(g, h5py.Group):
        raise ArtifactError(f"query {name!r} has no group", path)
    missing = [d for d in REQUIRED_PER_QUERY.get(fmt, []) if not isinstance(g.get(d), h5py.Dataset)]
    if missing:
        raise ArtifactError(f"incomplete {fmt} file: query {name!r} lacks datasets {', '.join(missing)}", path)
    return g


def _attr(f, key: str) -> str:
    v = f.attrs.get(key, "")
    return v.decode() if isinstance(v, bytes) else str(v)


def read_meta(f: "h5py.File") -> dict:
    """Root attributes of an open artifact, with config and inputs parsed."""
    meta = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()}
    for key in ("config", "inputs"):
        if key in meta:
            meta[key] = json.loads(meta[key])
    return meta


def is_up_to_date(path: str | Path, fmt: str, config: dict, inputs: dict) -> bool:
    """Whether ``path`` is a valid artifact made from the same config and inputs (then a stage may skip).

    False when it does not exist. An existing file that is invalid or was made otherwise is an InputError
    telling the user to pass --overwrite: an output is never replaced silently.
    """
    path = Path(path)
    if not path.exists():
        return False
    try:
        with open_h5(path, fmt) as f:
            meta = read_meta(f)
    except ArtifactError as e:
        raise InputError(f"exists and is not a valid {fmt} artifact ({str(e).split(': ', 1)[-1]}); "
                         "pass --overwrite to replace it", path) from None
    same_inputs = _input_ids(meta["inputs"]) == _input_ids(inputs)
    if meta["config"] != json.loads(json.dumps(config, sort_keys=True)) or not same_inputs:
        raise InputError("exists but was made from other inputs or settings; pass --overwrite to replace it", path)
    return True


def _input_ids(inputs: dict) -> dict:
    """Inputs without their paths: a moved but identical file is the same input."""
    return {k: {kk: vv for kk, vv in v.items() if kk != "path"} if isinstance(v, dict) else v
            for k, v in inputs.items()}


def query_group(f: "h5py.File", name: str) -> "h5py.Group":
    """The group of one query (created, nested on '/'); fails if it exists already."""
    from ..geometry.textio import name_fault

    fault = name_fault(name)
    if fault:
        raise InputError(f"query name {name!r} {fault}; it must be a relative path without whitespace")
    g = f.create_group(name)
    g.attrs["query_name"] = name
    return g


def query_names(f: "h5py.File") -> list[str]:
    """Names of all query groups in an open artifact, sorted."""
    import h5py

    names = []

    def visit(_, obj):
        if isinstance(obj, h5py.Group) and "query_name" in obj.attrs:
            names.append(_attr(obj, "query_name"))

    f.visititems(visit)
    return sorted(names)
