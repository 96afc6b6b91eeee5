"""ASGI entry of the kdqp planning service: ``uvicorn server.asgi:app`` (from the repository).

The settings come from the ``KDQP_*`` environment variables (see ``kdqp.env.example``).
``kdqp serve`` (or ``uvicorn --factory kdqp.service.app:create_app``) serves the same app.
This folder holds deployment files only; it is not an installed Python package.
"""

from kdqp.service.app import create_app
from kdqp.service.connection import freeze_heap

app = create_app()
freeze_heap()  # short collector pauses while serving (kdqp.service.connection.freeze_heap)
