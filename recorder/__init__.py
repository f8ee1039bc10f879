"""Recordings of a run: MCAP files written from the wire, read back for analysis, recovered after a crash."""
