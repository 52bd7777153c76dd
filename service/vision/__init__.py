"""Vision core: geometry, camera + crops, meshes, renderer, metrics. No Zenoh, no network I/O."""
