"""The LeRobot v3.0 format: reader, writer, merge, stats and fingerprints (imports no stage)."""
