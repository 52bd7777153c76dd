"""Benchmarks and soak harnesses: measure the parts, ship in none of them.

Modules, one command each: :mod:`.step` (``vipose-bench``: every stage of a
tracking step, fps per object count, end to end), :mod:`.service`
(``vipose-bench-service``: the service against a 25 Hz replay), :mod:`.soak`
(``vipose-soak``; ``--hostile``: :mod:`.hostile`), :mod:`.render`
(``vipose-bench-render``), :mod:`.network` (``vipose-bench-network``),
:mod:`.synth` (``vipose-bench-synth``), :mod:`.replay` (``vipose-bench-replay``).

They may import any part (the service's Zenoh node, the vision core, the
recordings package); no part imports them (tests/test_layering.py). They need
the ``service`` and ``replay`` extras.
"""
