"""The Zenoh node of the tracking service (``vipose-service``), on top of the vision core.

Modules, one job each: :mod:`.config` (TOML config, defaults, validation),
:mod:`.zenoh_config` (the session's zenoh.Config), :mod:`.catalogue` (meshes by
name or bytes, LRU by content hash), :mod:`.model_cache` (networks by path),
:mod:`.state_store` (atomic persistence), :mod:`.rig_state` (per-rig frame slot,
IMU, objects), :mod:`.registry` (the rigs; restore / persist), :mod:`.rig_worker`
(the per-rig tracking thread), :mod:`.queries` (init / reset / pose / objects /
stats answers), :mod:`.stats`, :mod:`.logs`, :mod:`.replies`, :mod:`.service`
(session, subscriptions, queryables, lifecycle) and :mod:`.cli`.

Nothing imports this package except its command-line entry points, the
benchmarks (:mod:`vipose.bench`) and the tests; the vision core never does.
See docs/service.md.
"""
