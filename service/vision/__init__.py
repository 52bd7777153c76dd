"""Vision core: what the running tracker needs (geometry, camera + crops, meshes, renderer,
network, tracker, IMU windows). No Zenoh, no network I/O."""
