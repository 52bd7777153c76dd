"""The object catalogue: built-in and procedural objects as textured meshes and GLB bytes.

Its own part (numpy, trimesh and Pillow; no vision core) so that the service
(built-in names), the clients' Foxglove view and data generation all reach it
without importing each other.
"""
