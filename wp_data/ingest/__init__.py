"""Recordings and datasets in: inspect (a report and a starter profile), filters, and ingest
into LeRobot v3.0."""
