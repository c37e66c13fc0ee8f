"""Per-query artifacts written in checkpoints, so that a killed batch run resumes where it stopped.

Results are buffered and flushed every ``flush_every`` queries: the current file is copied to a temporary
file beside it, the new query groups are appended there, and the copy replaces the file (``os.replace``).
A reader therefore always sees a complete, valid file, and a rerun skips the queries it already holds.
The writer holds the output's lock file (:mod:`.lock`) from opening to closing, so that a second process
writing the same file is refused instead of silently dropping the first one's queries.
"""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np

from ..errors import InputError
from .atomic import atomic_path
from .h5 import _input_ids, open_h5, query_group, query_names, read_meta, write_h5
from .lock import OutputLock


class BatchWriter:
    def __init__(self, path: str | Path, fmt: str, *, config: dict, inputs: dict, scene_id: str,
                 model_id: str | None = None, overwrite: bool = False, flush_every: int = 16):
        self.path, self.fmt, self.flush_every = Path(path), fmt, flush_every
        self.config, self.inputs, self.scene_id, self.model_id = config, inputs, scene_id, model_id
        self.pending: dict[str, dict] = {}
        self.done: set[str] = set()
        self.lock = OutputLock(self.path).acquire()
        try:
            if self.path.exists() and not overwrite:
                self.done = set(self._existing_names())
            else:
                write_h5(self.path, fmt, config=config, inputs=inputs, scene_id=scene_id, model_id=model_id,
                         fill=lambda f: None)
        except BaseException:
            self.lock.release()
            raise

    def _existing_names(self) -> list[str]:
        try:
            f = open_h5(self.path, self.fmt, scene_id=self.scene_id)
        except InputError as e:
            raise InputError(f"cannot resume: {str(e).split(': ', 1)[-1]}; pass --overwrite to start again",
                             self.path) from None
        with f:
            meta = read_meta(f)
            same = (meta["config"] == json.loads(json.dumps(self.config, sort_keys=True))
                    and _input_ids(meta["inputs"]) == _input_ids(self.inputs)
                    and meta.get("model_id") == self.model_id)
            if not same:
                raise InputError("exists but was made from other inputs or settings; pass --overwrite to start "
                                 "again", self.path)
            return query_names(f)

    def add(self, name: str, datasets: dict[str, np.ndarray], attrs: dict | None = None) -> None:
        self.pending[name] = {"datasets": datasets, "attrs": attrs or {}}
        if len(self.pending) >= self.flush_every:
            self.flush()

    def flush(self) -> None:
        if not self.pending:
            return
        import h5py

        with atomic_path(self.path) as tmp:
            shutil.copyfile(self.path, tmp)
            with h5py.File(tmp, "a") as f:
                for name, item in self.pending.items():
                    if name in f:
                        del f[name]
                    g = query_group(f, name)
                    for key, value in item["datasets"].items():
                        g.create_dataset(key, data=value)
                    for key, value in item["attrs"].items():
                        g.attrs[key] = value
        self.done.update(self.pending)
        self.pending.clear()

    def __enter__(self) -> "BatchWriter":
        return self

    def close(self) -> None:
        """Write what is pending and release the lock."""
        try:
            self.flush()
        finally:
            self.lock.release()

    def __exit__(self, *exc) -> None:
        self.close()  # also after Ctrl-C or SIGTERM: what was computed is kept
