"""MCAP recordings: synthesize, record, replay."""
