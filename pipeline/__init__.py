"""pipeline: the algorithms that turn a nonlinear system into an uncertain LFT, and the study script.

Subpackages and modules: PNLSS estimation, LPV factorisation, LFT realisation (``pipeline.lft``),
CFNN parameter reduction (``pipeline.cfnn``), IQC analysis (``pipeline.iqc``).
"""
