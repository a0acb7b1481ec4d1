"""The benchmark's runs as a command sees them: their keys, the file that resumes them, progress.

Each finished run of ``python -m agents.benchmark`` is kept at once in ``OUT/runs.jsonl``
(:class:`RunStore`) under its :func:`run_key`, so the same command run again after Ctrl-C (or a
crash) skips it; :class:`Progress` prints each run with its place among all, and an ETA.
"""

from __future__ import annotations

import json
from pathlib import Path

__all__ = ["Progress", "RunStore", "run_key"]


def run_key(problem_name: str, label: str, seed: int, budget: int, threshold_fraction: float) -> str:
    """The identity of one benchmark run, as stored in ``runs.jsonl`` to resume."""
    return json.dumps([problem_name, label, seed, budget, threshold_fraction])


class Progress:
    """Counts the runs of a benchmark and prints each with its place, the total and an ETA.

    ``planned`` lists each run's (problem, agent label) in order. The ETA sums, over the runs
    left, the mean wall time of the runs of the same agent label computed in this command (of all
    of them, for a label not run yet).
    """

    def __init__(self, planned: list[tuple[str, str]], log=print) -> None:
        self.left, self.log = list(planned), log
        self.done, self.walls = 0, {}

    @property
    def total(self) -> int:
        return self.done + len(self.left)

    def skip(self, key: tuple[str, str]) -> None:
        """The runs of ``key`` will not be run (the agent cannot run on the problem)."""
        self.left = [k for k in self.left if k != key]

    def __call__(self, key: tuple[str, str], text: str, wall: float | None) -> None:
        """A run of ``key`` ended (``wall``: its seconds if computed now, None if resumed)."""
        self.left.remove(key)
        self.done += 1
        if wall is not None:
            self.walls.setdefault(key[1], []).append(wall)
        every = [w for walls in self.walls.values() for w in walls]
        eta = ""
        if every and self.left:
            mean = {label: sum(w) / len(w) for label, w in self.walls.items()}
            rest = sum(mean.get(label, sum(every) / len(every)) for _, label in self.left)
            eta = f", ETA {_duration(rest)}"
        self.log(f"  [{self.done}/{self.total}{eta}] {text}")


def _duration(seconds: float) -> str:
    minutes, s = divmod(int(round(seconds)), 60)
    hours, minutes = divmod(minutes, 60)
    return f"{hours} h {minutes} min" if hours else f"{minutes} min {s} s" if minutes else f"{s} s"


class RunStore:
    """``OUT/runs.jsonl``: each finished run, one JSON line, written as soon as it ends, so a
    command stopped by Ctrl-C (or a crash) is resumed by the same command: the runs it finished
    are not run again."""

    def __init__(self, folder: Path) -> None:
        self.path = folder / "runs.jsonl"

    def load(self) -> dict[str, dict]:
        """The finished runs by :func:`run_key`; a last line cut short by a kill is cut off."""
        if not self.path.exists():
            return {}
        text = self.path.read_text()
        if text and not text.endswith("\n"):
            text = text[: text.rfind("\n") + 1]
            self.path.write_text(text)
        finished = {}
        for line in text.splitlines():
            try:
                entry = json.loads(line)
                finished[entry["key"]] = entry["run"]
            except (ValueError, KeyError, TypeError):
                continue
        return finished

    def record(self, key: str, run: dict) -> None:
        with open(self.path, "a") as fh:
            fh.write(json.dumps({"key": key, "run": run}) + "\n")
