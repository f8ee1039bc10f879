"""Central diagnoser: thresholds, detectors, the signature table and the isolation decision."""
