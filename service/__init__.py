"""The tracking service: a vision core with no Zenoh (vision/) and the Zenoh node on top."""
