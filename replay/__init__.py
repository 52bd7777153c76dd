"""MCAP recordings over the protocol: the format, record, replay, import users' data."""
