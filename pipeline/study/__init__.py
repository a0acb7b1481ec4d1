"""The study runner: the stages of the seed paper's case study wired into one cached, resumable run.

``python -m pipeline`` (:mod:`pipeline.study.command`) runs :class:`pipeline.study.study.Study`
on a configuration (:mod:`pipeline.study.config`, :mod:`pipeline.study.settings`); the stages are
cached and run side by side by :mod:`pipeline.study.stages`, and the report is written by
:mod:`pipeline.study.report` (with :mod:`pipeline.study.findings` and :mod:`pipeline.study.plots`).
The runner imports the modelling steps of :mod:`pipeline` (PNLSS, LPV, LFT, coverage data, error
gain, CFNN, IQC); no step imports the runner (``docs/ARCHITECTURE.md``). Nothing is imported here,
so that :mod:`pipeline.study.threads` can set the BLAS threads before numpy loads.
"""
