"""Helpers shared by the tests, one module per test folder (not tests themselves).

Imported as ``from tests.support.service import ...``: the repository root is on
``sys.path`` through ``[tool.pytest.ini_options] pythonpath = ["."]`` (the same under
``pytest`` from the repository root and ``scripts/test.sh``). Fixtures pytest must find
stay in the folders' ``conftest.py`` files, which import what they need from here.

- :mod:`tests.support.service`: the service tests (running service, FakeRig, collectors)
- :mod:`tests.support.clients`: the client tests (loopback peers, a fake service, CLIs)
- :mod:`tests.support.protocol`: Hypothesis strategies of valid protocol messages
- :mod:`tests.support.replay`: the replay/record tests (small recordings, peers)
- :mod:`tests.support.render`: the headless renderer fixture (vision, objects)
- :mod:`tests.support.venv`: fresh venvs of the install tests (base install, each extra)
"""
