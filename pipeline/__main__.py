"""``python -m pipeline``: the whole case study, end to end (:mod:`pipeline.study.command`)."""

from __future__ import annotations

from pipeline.study.command import main

if __name__ == "__main__":
    raise SystemExit(main())
