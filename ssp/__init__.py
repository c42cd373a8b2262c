"""SSP: single-shot trajectory prediction for all agents of a scene (library).

Layers, bottom to top (docs/architecture.md; a package imports only from its own layer or the
ones below, checked by tests/test_architecture.py): :mod:`ssp.core` -> :mod:`ssp.data` ->
:mod:`ssp.contracts` -> :mod:`ssp.evaluation`, :mod:`ssp.training` -> :mod:`ssp.models` ->
:mod:`ssp.registry` -> :mod:`ssp.commands`, :mod:`ssp.cli` (and the service, ``app/``).
"""
