"""UGV dynamic-tracking runtime: estimation, prediction and control of a UGV that follows a drone."""

__version__ = "0.1.0"
