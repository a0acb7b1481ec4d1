"""The spill file: a worker's simulated batches, kept on local disk until the storage holds them.

A CMA-ES run with a spill file (``CmaEs(spill_file=...)``; ``lftgym workers`` gives worker I
``--out/worker-I.spill``) appends each batch to it as soon as the batch is simulated, before it
tries to store it, and empties the file once the storage holds every batch in it. So neither a
kill nor a database that stays away loses a simulated batch: the next run with the same file
stores what the storage lacks (each batch has an id, so a batch that reached the storage before
the kill is not stored twice). The file is JSON lines, one per record, written with a flush (it
survives the death of the process, not of the machine):

- ``{"island": NAME, "run": K, "settings": {...}}``: study-run K was created with these CMA-ES
  settings, and its first trial (which holds them) is not stored yet;
- ``{"island": NAME, "run": K, "batch": {"id", "generation", "x", "values"}}``: a simulated batch.

A last line cut short by a kill is ignored, and cut off before the next record is written.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from lftgym.errors import ConfigError

__all__ = ["Spill"]


class Spill:
    """The spill file ``path`` of island ``island``.

    Parameters
    ----------
    path : str or Path
        The file (created on the first record).
    island : str
        The island whose batches it keeps; a file that holds another island's is refused.
    """

    def __init__(self, path: str | os.PathLike, island: str) -> None:
        self.path = Path(path)
        self.island = island
        self._file = None

    def _append(self, record: dict) -> None:
        if self._file is None:
            self._cut_torn_tail()
            self._file = open(self.path, "a", encoding="utf-8")  # noqa: SIM115  (kept open)
        self._file.write(json.dumps({"island": self.island, **record}, separators=(",", ":")) + "\n")
        self._file.flush()

    def _cut_torn_tail(self) -> None:
        """Cut a last line without its newline (a writer killed half-way through it)."""
        if not self.path.exists():
            return
        data = self.path.read_bytes()
        if data and not data.endswith(b"\n"):
            with open(self.path, "rb+") as f:
                f.truncate(data.rfind(b"\n") + 1)

    def run(self, k: int, settings: dict) -> None:
        """Record that study-run ``k`` was created with ``settings``."""
        self._append({"run": int(k), "settings": settings})

    def batch(self, k: int, batch: dict) -> None:
        """Record a simulated batch of study-run ``k``."""
        self._append({"run": int(k), "batch": batch})

    def clear(self) -> None:
        """Empty the file: the storage holds everything in it."""
        if self._file is not None:
            self._file.truncate(0)
            self._file.flush()
        elif self.path.exists():
            self.path.write_bytes(b"")

    def close(self) -> None:
        """Close the file: what it holds stays, an empty file is removed."""
        if self._file is not None:
            self._file.close()
            self._file = None
        if self.path.exists() and self.path.stat().st_size == 0:
            self.path.unlink()

    def _records(self) -> list[dict]:
        """The file's records (without a torn last line)."""
        if not self.path.exists():
            return []
        records = []
        for number, line in enumerate(self.path.read_text(encoding="utf-8").split("\n")[:-1], 1):
            try:
                record = json.loads(line)
                record["run"] = int(record["run"])
                if not isinstance(record["island"], str):
                    raise TypeError
            except (ValueError, KeyError, TypeError):
                raise ConfigError(f"line {number} of the spill file {self.path} is not a spilled "
                                  "batch; move the file away (it is not one of agents.cmaes')"
                                  ) from None
            records.append(record)
        return records

    def pending(self) -> dict[int, dict]:
        """What the file keeps: ``{k: {"settings": dict or None, "batches": [batch, ...]}}`` by run.

        Raises
        ------
        ConfigError
            If the file holds another island's batches, or a line that is not one of its records.
        """
        runs: dict[int, dict] = {}
        for record in self._records():
            if record["island"] != self.island:
                raise ConfigError(
                    f"the spill file {self.path} keeps unsaved simulations of island "
                    f"{record['island']!r}, not {self.island!r}: run the command that wrote it "
                    "again (the same --study, --first-worker and --out) to store them, or move "
                    "the file away")
            entry = runs.setdefault(record["run"], {"settings": None, "batches": []})
            if "settings" in record:
                entry["settings"] = record["settings"]
            if "batch" in record:
                entry["batches"].append(record["batch"])
        return runs

    def simulations(self) -> int:
        """Simulations the file keeps (of any island; 0 for a file that is not a spill file)."""
        try:
            return sum(len(r["batch"]["x"]) for r in self._records() if "batch" in r)
        except (ConfigError, KeyError, TypeError):
            return 0
