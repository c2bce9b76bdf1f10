"""Logs: the s2r-log/1 MCAP contract, a recovering reader, a writer, CSV importers."""
