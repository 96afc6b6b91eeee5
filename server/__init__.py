"""kdqp HTTP planning service (FastAPI + uvicorn); see :func:`server.app.create_app`.

Kept free of imports: worker processes import :mod:`server.workers` first.
"""
