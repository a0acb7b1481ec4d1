"""On-disk cache of pipeline stages: keyed by a hash of settings and inputs, written atomically.

A stage's artefact is stored as ``<root>/<stage>-<key>.pkl``; the key hashes the stage's settings
and the keys of the artefacts it consumed, so a changed setting invalidates exactly the stages that
depend on it. Files are written to a temporary name and renamed, so an interrupted run never
leaves a half-written artefact; a file that cannot be read back is reported and recomputed.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import pickle
import tempfile
from collections.abc import Callable, Mapping
from dataclasses import asdict, is_dataclass
from pathlib import Path
from typing import Any

import numpy as np

from lftgym.errors import ConfigError

log = logging.getLogger("lftgym.pipeline")

_MAGIC = b"lftgym-stage-v1\n"


def _canonical(value: Any) -> Any:
    """A JSON-serialisable, order-stable form of settings (dataclasses, arrays, mappings)."""
    if is_dataclass(value) and not isinstance(value, type):
        return _canonical(asdict(value))
    if isinstance(value, Mapping):
        return {str(k): _canonical(v) for k, v in sorted(value.items(), key=lambda kv: str(kv[0]))}
    if isinstance(value, (list, tuple)):
        return [_canonical(v) for v in value]
    if isinstance(value, np.ndarray):
        return {"__array__": hashlib.sha256(np.ascontiguousarray(value).tobytes()).hexdigest(),
                "shape": list(value.shape), "dtype": str(value.dtype)}
    if isinstance(value, (np.floating, np.integer, np.bool_)):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    return value


def stage_key(stage: str, settings: Any, inputs: Mapping[str, str] | None = None) -> str:
    """Hash of a stage's name, settings and the keys of its input artefacts (16 hex digits)."""
    payload = json.dumps({"stage": stage, "settings": _canonical(settings), "inputs": dict(inputs or {})},
                         sort_keys=True, default=repr)
    return hashlib.sha256(payload.encode()).hexdigest()[:16]


class StageCache:
    """A folder of stage artefacts.

    Parameters
    ----------
    root : path
        The folder; created if missing. A folder that cannot be written raises ConfigError.
    """

    def __init__(self, root: str | os.PathLike) -> None:
        self.root = Path(root)
        try:
            self.root.mkdir(parents=True, exist_ok=True)
            probe = self.root / ".write-test"
            probe.write_bytes(b"")
            probe.unlink()
        except OSError as exc:
            raise ConfigError(f"cannot write to the cache folder {self.root}: {exc}; "
                              "choose another folder with --out") from exc

    def path(self, stage: str, key: str) -> Path:
        """File of a stage's artefact."""
        return self.root / f"{stage}-{key}.pkl"

    def load(self, stage: str, key: str) -> tuple[bool, Any]:
        """``(True, artefact)`` when a readable artefact exists, else ``(False, None)``."""
        path = self.path(stage, key)
        if not path.exists():
            return False, None
        try:
            blob = path.read_bytes()
            if not blob.startswith(_MAGIC):
                raise ValueError("unknown file header")
            digest, body = blob[len(_MAGIC):len(_MAGIC) + 64], blob[len(_MAGIC) + 64:]
            if hashlib.sha256(body).hexdigest().encode() != digest:
                raise ValueError("checksum mismatch")
            return True, pickle.loads(body)
        except Exception as exc:  # noqa: BLE001 - any unreadable file is recomputed
            log.warning("stage %s: cached artefact %s is corrupt (%s); recomputing it", stage, path.name, exc)
            return False, None

    def save(self, stage: str, key: str, artefact: Any) -> Path:
        """Write an artefact atomically (temporary file, fsync, rename)."""
        body = pickle.dumps(artefact, protocol=pickle.HIGHEST_PROTOCOL)
        blob = _MAGIC + hashlib.sha256(body).hexdigest().encode() + body
        path = self.path(stage, key)
        fd, tmp = tempfile.mkstemp(dir=self.root, prefix=f".{stage}-", suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as handle:
                handle.write(blob)
                handle.flush()
                os.fsync(handle.fileno())
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        return path

    def lookup(self, stage: str, settings: Any,
               inputs: Mapping[str, str] | None = None) -> tuple[str, bool, Any]:
        """``(key, from_cache, artefact)``: the stage's key and its stored artefact (None if absent)."""
        key = stage_key(stage, settings, inputs)
        hit, artefact = self.load(stage, key)
        if hit:
            log.info("stage %s: loaded from cache (%s)", stage, key)
        else:
            log.info("stage %s: computing (%s)", stage, key)
        return key, hit, artefact

    def run(self, stage: str, settings: Any, compute: Callable[[], Any],
            inputs: Mapping[str, str] | None = None) -> tuple[Any, str, bool]:
        """Load a stage's artefact or compute and store it.

        Returns ``(artefact, key, from_cache)``.
        """
        key, hit, artefact = self.lookup(stage, settings, inputs)
        if hit:
            return artefact, key, True
        artefact = compute()
        self.save(stage, key, artefact)
        return artefact, key, False
