"""Routers of the service, one module per resource (each exposes ``router``).

A new resource is a new module here and one ``include_router`` line in
:func:`kdqp.service.app.create_app`.
"""
