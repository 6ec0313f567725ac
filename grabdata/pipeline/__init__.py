"""The pipeline: stages declared once, planned into work units, run by an executor, committed to the store."""

from grabdata.pipeline.stage import STAGES, Stage, UnitResult, WorkUnit, register

__all__ = ["STAGES", "Stage", "UnitResult", "WorkUnit", "register"]
