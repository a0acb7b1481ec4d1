"""On-disk cache of pipeline stages: keyed by settings and by the content of the inputs, written atomically.

A stage's artefact is stored as ``<root>/<stage>-<key>.pkl``. The key hashes the stage's name, its
settings and the *refs* of the artefacts it consumed. A ref (:attr:`Artefact.ref`) joins the
producing stage's key with a digest of its result's content, so it changes when an upstream
setting changes and also when an upstream stage is recomputed and gives another result (a CFNN
retrained under a wall-clock budget, a file that was corrupt): every stage below it then gets a new
key and is recomputed, never served a result computed from something else. Wall-clock measurements
are not content (see :func:`content_digest`): a recomputation that gives the same result keeps the
stages below it.

Each file records the stage name and key it was written for; a file found under another name (a
valid artefact copied or renamed) is rejected, like a corrupt one, and the stage is recomputed.
Files are written to a temporary name and renamed, so an interrupted run never leaves a
half-written artefact; a write that fails raises :class:`CacheWriteError`, whose one-line message
says what is kept and how to resume.
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import os
import pickle
import tempfile
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, is_dataclass
from pathlib import Path
from typing import Any

import numpy as np

from lftgym.errors import ConfigError, LftgymError

log = logging.getLogger("lftgym.pipeline")

_MAGIC = b"lftgym-stage-v2\n"
_OLD_MAGICS = (b"lftgym-stage-v1\n",)
_CLOCK_KEYS = frozenset({"seconds", "timings"})
#: modules that classes in stored artefacts were pickled from, and where those classes are now
#: (the coverage database moved with the runner's move to pipeline.study)
_MOVED = {"pipeline.cases": "pipeline.coverage_data"}


class CacheWriteError(LftgymError, OSError):
    """A stage's artefact could not be written (folder made read-only, disk full)."""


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
    """Hash of a stage's name, settings and the refs of its input artefacts (16 hex digits)."""
    payload = json.dumps({"stage": stage, "settings": _canonical(settings), "inputs": dict(inputs or {})},
                         sort_keys=True, default=repr)
    return hashlib.sha256(payload.encode()).hexdigest()[:16]


def _without_clock(value: Any) -> Any:
    """``value`` with the wall-clock entries of its dicts, lists and tuples left out."""
    if isinstance(value, dict):
        return {k: _without_clock(v) for k, v in value.items()
                if not (isinstance(k, str) and (k in _CLOCK_KEYS or k.endswith("_seconds")))}
    if isinstance(value, list):
        return [_without_clock(v) for v in value]
    if isinstance(value, tuple):
        return tuple(_without_clock(v) for v in value)
    return value


class _Unpickler(pickle.Unpickler):
    """Reads artefacts pickled before a class moved (:data:`_MOVED`) as the class it is now."""

    def find_class(self, module: str, name: str) -> Any:
        return super().find_class(_MOVED.get(module, module), name)


def content_digest(value: Any) -> str:
    """Digest of a stage result's content (16 hex digits).

    The pickle of ``value`` hashed without its wall-clock measurements: the entries named
    ``seconds``, ``timings`` or ``*_seconds`` of the dicts in it (through dicts, lists and
    tuples), so recomputing a deterministic stage gives the same digest. A measurement kept under
    another name, or inside another object, only makes the digest change more often: dependants
    are then recomputed, never served stale.
    """
    body = pickle.dumps(_without_clock(value), protocol=pickle.HIGHEST_PROTOCOL)
    return hashlib.sha256(body).hexdigest()[:16]


@dataclass(frozen=True)
class Artefact:
    """A stage's stored result and what it was computed from.

    Attributes
    ----------
    stage, key : str
        The stage and the key it is stored under.
    digest : str
        :func:`content_digest` of ``value``.
    value : object
        The result.
    seconds : float
        Wall time of the original computation (also when read back from the cache).
    time_limited : bool
        The result may depend on wall time: it was computed under a time limit that it reached
        (or may have reached), so another machine or run can give another one.
    from_cache : bool
        Read back from the folder rather than computed by this run.
    """

    stage: str
    key: str
    digest: str
    value: Any
    seconds: float
    time_limited: bool
    from_cache: bool

    @property
    def ref(self) -> str:
        """What a dependant puts in its ``inputs``: the key and the content digest."""
        return f"{self.key}-{self.digest}"

    def entry(self) -> dict[str, Any]:
        """The summary a study reports per stage (no value)."""
        return {"key": self.key, "ref": self.ref, "from_cache": self.from_cache, "seconds": self.seconds,
                "time_limited": self.time_limited}


class StageCache:
    """A folder of stage artefacts.

    Parameters
    ----------
    root : path
        The folder; created if missing. A folder that cannot be written raises ConfigError.

    Attributes
    ----------
    kept : dict
        Stage name -> key of each artefact this cache object has read back or stored: what a run
        that stops here can resume from.
    """

    def __init__(self, root: str | os.PathLike) -> None:
        self.root = Path(root)
        self.kept: dict[str, str] = {}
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

    def load(self, stage: str, key: str) -> Artefact | None:
        """The stored artefact of ``stage`` under ``key``; None when absent or not usable.

        A file that is corrupt, of an older format, or written for another stage or key (copied or
        renamed) is not used; the reason is logged.
        """
        path = self.path(stage, key)
        if not path.exists():
            return None
        try:
            blob = path.read_bytes()
            if blob.startswith(_OLD_MAGICS):
                raise ValueError("written by an older version of the cache")
            if not blob.startswith(_MAGIC):
                raise ValueError("unknown file header")
            checksum, body = blob[len(_MAGIC):len(_MAGIC) + 64], blob[len(_MAGIC) + 64:]
            if hashlib.sha256(body).hexdigest().encode() != checksum:
                raise ValueError("checksum mismatch")
            record = pickle.loads(body)
            owner = (record["stage"], record["key"])
            if owner == (stage, key):
                value = _Unpickler(io.BytesIO(record["value"])).load()
                art = Artefact(stage=stage, key=key, digest=record["digest"], value=value,
                               seconds=record["seconds"], time_limited=record["time_limited"], from_cache=True)
        except Exception as exc:  # noqa: BLE001 - any unreadable file is recomputed
            log.warning("stage %s: cached artefact %s is corrupt (%s); recomputing it", stage, path.name, exc)
            return None
        if owner != (stage, key):
            log.warning("stage %s: %s holds the artefact of stage %s with key %s, not this stage's (key %s): "
                        "rejected, recomputing it", stage, path.name, *owner, key)
            return None
        self.kept[stage] = key
        return art

    def save(self, stage: str, key: str, value: Any, *, seconds: float, time_limited: bool = False) -> Artefact:
        """Write a result atomically (temporary file, fsync, rename); return it as an artefact.

        Raises
        ------
        CacheWriteError
            The file could not be written; nothing is left under its name.
        """
        art = Artefact(stage=stage, key=key, digest=content_digest(value), value=value, seconds=seconds,
                       time_limited=time_limited, from_cache=False)
        record = {"stage": stage, "key": key, "digest": art.digest, "seconds": seconds, "time_limited": time_limited,
                  "value": pickle.dumps(value, protocol=pickle.HIGHEST_PROTOCOL)}
        body = pickle.dumps(record, protocol=pickle.HIGHEST_PROTOCOL)
        blob = _MAGIC + hashlib.sha256(body).hexdigest().encode() + body
        tmp = None
        try:
            fd, tmp = tempfile.mkstemp(dir=self.root, prefix=f".{stage}-", suffix=".tmp")
            with os.fdopen(fd, "wb") as handle:
                handle.write(blob)
                handle.flush()
                os.fsync(handle.fileno())
            os.replace(tmp, self.path(stage, key))
        except OSError as exc:
            self._discard(tmp)
            kept = ", ".join(self.kept) or "none"
            raise CacheWriteError(
                f"stage {stage}: cannot store its result in {self.root} ({type(exc).__name__}: {exc}); kept: "
                f"the {len(self.kept)} stage(s) of this run stored there ({kept}); make the folder writable "
                "(or free space) and run the same command again to resume from them") from exc
        except BaseException:
            self._discard(tmp)
            raise
        self.kept[stage] = key
        return art

    @staticmethod
    def _discard(tmp: str | None) -> None:
        """Remove a temporary file if one was made (it may be unremovable in a read-only folder)."""
        if tmp is not None:
            try:
                Path(tmp).unlink(missing_ok=True)
            except OSError:
                log.warning("could not remove the temporary file %s", tmp)

    def lookup(self, stage: str, settings: Any, inputs: Mapping[str, str] | None = None, *,
               retry: Callable[[Artefact], str | None] | None = None) -> tuple[str, Artefact | None]:
        """``(key, artefact)``: the stage's key and its stored artefact (None if absent or retried).

        Parameters
        ----------
        stage, settings, inputs
            As for :func:`stage_key`; ``inputs`` maps names to the refs of the artefacts consumed.
        retry : callable, optional
            Given a stored artefact, the reason to compute it again (a recorded timeout), or None to
            use it.
        """
        key = stage_key(stage, settings, inputs)
        art = self.load(stage, key)
        reason = None if art is None or retry is None else retry(art)
        if reason is not None:
            self.kept.pop(stage, None)
            log.info("stage %s: stored result not used: %s; computing again (%s)", stage, reason, key)
            return key, None
        if art is None:
            log.info("stage %s: computing (%s)", stage, key)
        else:
            log.info("stage %s: loaded from cache (%s)", stage, key)
        return key, art

    def run(self, stage: str, settings: Any, compute: Callable[[], Any], inputs: Mapping[str, str] | None = None,
            *, time_limit: float | None = None) -> Artefact:
        """Load a stage's artefact, or compute and store it.

        Parameters
        ----------
        stage, settings, inputs
            As for :meth:`lookup`.
        compute : callable
            Returns the stage's result.
        time_limit : float, optional
            The wall-clock budget that ``compute`` stops at (s); a computation that took at least
            that long is stored as :attr:`Artefact.time_limited`.
        """
        key, art = self.lookup(stage, settings, inputs)
        if art is not None:
            return art
        start = time.perf_counter()
        value = compute()
        seconds = time.perf_counter() - start
        return self.save(stage, key, value, seconds=seconds,
                         time_limited=time_limit is not None and seconds >= time_limit)
