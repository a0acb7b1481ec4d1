"""pipeline: the algorithms that turn a nonlinear system into an uncertain LFT, and the study runner.

The modelling steps: structure detection (``pipeline.structure``), PNLSS estimation
(``pipeline.pnlss``), LPV factorisation (``pipeline.lpv``), LFT realisation (``pipeline.lft``),
interconnections (``pipeline.interconnect``), coverage data (``pipeline.coverage_data``), the
Delta_E bound by falsification (``pipeline.error_gain``), CFNN parameter reduction
(``pipeline.cfnn``), IQC analysis (``pipeline.iqc``). The runner that wires them into the case
study is ``pipeline.study``; it imports the steps, never the reverse.
"""
