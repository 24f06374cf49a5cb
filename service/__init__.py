"""Tessera's render service: FastAPI app, durable tile queue (SQLite or Redis), supervised workers, client.

``app`` (create_app), ``api/`` (one router per resource), ``schemas``, ``settings`` (TESSERA_* variables),
``queue/`` (the backend interface with memory, SQLite and Redis implementations), ``worker`` (lease ->
render_tile -> complete, and the supervisor), ``events`` / ``STREAMS.md`` (SSE and WebSocket frames),
``results`` (partial and final images), ``client`` (typed httpx client), ``commands`` / ``cli`` (the
``tessera`` command), ``rendering`` (admitting a job, and the render functions workers call), ``progress``
(a job's progress), ``errors`` (the storage failures the API maps to 429 / 503 / 507).
"""
