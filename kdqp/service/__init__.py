"""The kdqp HTTP planning service (FastAPI + uvicorn); see :func:`kdqp.service.app.create_app`.

Layers: :mod:`~kdqp.service.routes` (one module per resource) use
:mod:`~kdqp.service.deps` (settings, service, token), :mod:`~kdqp.service.admission`
(reading and checking a request) and :mod:`~kdqp.service.state` (the pool of
:mod:`~kdqp.service.worker` processes in :mod:`~kdqp.service.pool`, and the
:mod:`~kdqp.service.jobs` with their results on disk in :mod:`~kdqp.service.results`);
every error answer is built by :mod:`~kdqp.service.errors` (through
:mod:`~kdqp.service.handlers` and :mod:`~kdqp.service.middleware`); response models are
in :mod:`~kdqp.service.views`.

Kept free of imports: worker processes import :mod:`kdqp.service.worker` only.
"""
