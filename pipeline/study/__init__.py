"""The study runner: the stages of the seed paper's case study wired into one cached, resumable run.

``python -m pipeline`` (:mod:`pipeline.study.command`) runs :class:`pipeline.study.study.Study`
on a configuration (:mod:`pipeline.study.config`, :mod:`pipeline.study.settings`) and writes its
report (:mod:`pipeline.study.report`, :mod:`pipeline.study.plots`).
The runner imports the modelling steps of :mod:`pipeline` (PNLSS, LPV, LFT, coverage data, CFNN,
IQC); no step imports the runner. Nothing is imported here, so that
:mod:`pipeline.study.threads` can set the BLAS threads before numpy loads.
"""
