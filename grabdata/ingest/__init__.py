"""The ingest stage: C3D files → ``sequences``, ``markers`` (and ``analog``) Parquet tables and one MCAP per sequence."""

from grabdata.ingest.naming import SequenceIdentity, infer_identity
from grabdata.ingest.tables import analog_table, markers_table, sequence_row

__all__ = ["SequenceIdentity", "infer_identity", "analog_table", "markers_table", "sequence_row"]
